"""Rotation self-consistency of the shared BEV map, with the shipped 360-degree weights.

One seeded simulated cloud (parking, hdl64, seed 2024, scene ``SCENE``, split test, the clean world)
is expressed in a frame turned by theta about the sensor origin, encoded there and brought back two
ways: the *map path* (``warp_to_receiver`` with the turned->original transform, then head + decode:
what feature-level fusion does) and the *boxes path* (decode in the turned frame, then move the
boxes: what late fusion does).  Both are compared with the boxes of the unturned encoding.  A
reference box is an unturned box with score >= 0.5 whose centre is within 30 m of the pivot and 2 m
inside the grid in both frames; it is *matched* when a box of the path (any decoded score >= 0.05)
has BEV IoU >= 0.5 with it (greedy one-to-one).  ``bench/equivariance.py`` runs the same comparison
over more clouds (docs/benchmarks.md, "Rotation self-consistency").

The grid is centred on the sensor (x in [-70.4, 70.4], y in [-40, 40]) and the origin is a corner of
the 0.4 m pillar grid and of the 0.8 m map grid, so a quarter or a half turn about it maps every
pillar onto a pillar with exactly the same points (asserted below) and every map cell onto a map
cell (the warp is an exact copy, bilinear == nearest).

Tolerances (measured on this cloud with the 5,300-step weights and the decode caps 500 / 4096; the
front grid's cap of 100 boxes had hidden some of the low-score matches):

(a) theta = 0: boxes within 1e-4 m / rad, scores within 1e-5, same count, both paths; the warped
    map equals the map bit for bit.
(b) boxes path of the single-vehicle weights (``ego``), +-90 and 180 degrees: matched >= 80 % of
    the reference boxes (100, 98, 96 %), mean centre error <= 0.40 m = half a map cell (<= 0.25 m),
    mean |yaw error| mod 180 <= 10 degrees (<= 4.9), mean |score diff| <= 0.30 (<= 0.10).  Trained
    on the whole ring of rotations on a grid around the sensor, the detector reads a turned scene as
    well as the original: the front grid's known failure (a half turn matched 16 %) is gone.
(c) map path of ``ego``, the defect: the warped-back map keeps at most 60 % of the boxes path's
    matches (25 of 54 and 26 of 53 at +-90, 6 of 52 at 180 degrees).  The warp is exact there, so
    the loss is the channels still describing headings and offsets in the turned frame.  Control: an
    8 m shift keeps every match (54 of 54).
(d) map path of the fused network (``fcooper``, trained with warped sender maps in the loop): it
    keeps >= 85 % of the boxes path's matches at +-90 and 180 degrees (47 of 47, 48 of 48, 48 where
    the boxes path has 47): what the loop teaches the RPN about turned maps.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from coff.data.types import Detections
from coff.eval.metrics import box_agreement
from coff.fusion.warp import warp_to_receiver
from coff.geometry.boxes import transform_boxes
from coff.geometry.transforms import invert, transform_points
from coff.model.detector import load_detector
from coff.sim.simulate import SimConfig, simulate_scenario

ORIGIN = (0.0, 0.0)
RADIUS_M, MARGIN_M = 30.0, 2.0
REF_SCORE, IOU, DECODE_SCORE = 0.5, 0.5, 0.05
SCENE = 2  # the scene index of the cloud
MIN_REFERENCE = 8  # fewer reference boxes would make the fractions below meaningless

TURNS = (90.0, -90.0, 180.0)
# (b) boxes path of the single-vehicle weights
LATE_MIN_MATCHED, LATE_MAX_CENTRE_M, LATE_MAX_YAW_DEG, LATE_MAX_SCORE = 0.80, 0.40, 10.0, 0.30
# (c) map path of the single-vehicle weights
MAP_MAX_SHARE_OF_LATE = 0.60  # warped-back map keeps at most this share of the boxes path's matches
SHIFT_M, SHIFT_MIN_MATCHED = 8.0, 0.90
# (d) map path of the fused network
FUSED_MIN_SHARE_OF_LATE = 0.85


def turn_about(theta_deg: float, pivot) -> np.ndarray:
    """Turned->original 4x4: rotation by theta about z through ``pivot``; exact for multiples of 90."""
    c, s = math.cos(math.radians(theta_deg)), math.sin(math.radians(theta_deg))
    if theta_deg % 90 == 0:
        c, s = float(round(c)), float(round(s))
    T = np.identity(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = np.asarray(pivot) - T[:2, :2] @ np.asarray(pivot)
    return T


def shift_x(metres: float) -> np.ndarray:
    T = np.identity(4)
    T[0, 3] = -metres
    return T


@pytest.fixture(scope="module")
def setup():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    detector = load_detector("ego")
    # The clean world: this test is about the geometry of the two paths, not the detector's domain gap.
    cfg = SimConfig(scenario="parking", lidar="hdl64", n_senders=0, n_frames=1, seed=2024, index=SCENE, split="test",
                    world="clean")
    points = next(iter(simulate_scenario(cfg))).receiver.points
    fmap = _encode(detector, points)
    yield detector, points, fmap, _decode(detector, fmap)
    torch.set_num_threads(threads)


def _encode(detector, points: np.ndarray) -> torch.Tensor:
    with torch.no_grad():
        return detector.encode(torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)))


def _decode(detector, fmap: torch.Tensor) -> Detections:
    with torch.no_grad():
        return detector.decode(detector.head(fmap[None]), score_threshold=DECODE_SCORE)[0]


def _paths(detector, points, T, mode="bilinear"):
    """(map-path detections, boxes-path detections, turned map, warped map), original frame."""
    fmap = _encode(detector, transform_points(points, invert(T)))
    warped, _ = warp_to_receiver(fmap, T, detector.cfg.grid, mode=mode)
    turned = _decode(detector, fmap)
    return _decode(detector, warped), Detections(transform_boxes(turned.boxes, T), turned.scores), fmap, warped


def _region(boxes: np.ndarray, T: np.ndarray, grid, pivot) -> np.ndarray:
    def inside(xy):
        return ((xy[:, 0] >= grid.x_range[0] + MARGIN_M) & (xy[:, 0] < grid.x_range[1] - MARGIN_M)
                & (xy[:, 1] >= grid.y_range[0] + MARGIN_M) & (xy[:, 1] < grid.y_range[1] - MARGIN_M))
    xy = boxes[:, :2]
    disc = np.hypot(xy[:, 0] - pivot[0], xy[:, 1] - pivot[1]) <= RADIUS_M
    return disc & inside(xy) & inside((xy - T[:2, 3]) @ T[:2, :2])


def _compare(ref: Detections, cand: Detections, region: np.ndarray) -> dict:
    a = box_agreement(ref, cand, region, REF_SCORE, IOU)
    mean = lambda v: float(np.mean(v)) if a.matched else math.nan
    return {"ref": a.ref, "matched": a.matched, "share": a.matched / max(a.ref, 1),
            "centre": mean(a.centre_m), "yaw": mean(a.yaw_deg), "score": mean(a.score)}


def test_zero_turn_reproduces_the_unturned_boxes_exactly(setup):
    detector, points, fmap, ref = setup
    T = turn_about(0.0, ORIGIN)
    assert np.array_equal(T, np.identity(4))
    via_map, via_boxes, turned, warped = _paths(detector, points, T)
    assert torch.equal(turned, fmap) and torch.equal(warped, fmap)
    for det in (via_map, via_boxes):
        assert len(det.boxes) == len(ref.boxes) > 0
        np.testing.assert_allclose(det.boxes, ref.boxes, rtol=0, atol=1e-4)
        np.testing.assert_allclose(det.scores, ref.scores, rtol=0, atol=1e-5)


@pytest.mark.parametrize("theta", [90.0, -90.0])
def test_quarter_turn_about_the_origin_maps_pillars_onto_pillars(setup, theta):
    detector, points, _, _ = setup
    g = detector.cfg.grid
    T = turn_about(theta, ORIGIN)

    def counts(p):  # (ny, nx) points per pillar as the voxeliser keeps them
        pillars = detector.voxelizer([torch.from_numpy(np.ascontiguousarray(p))])
        out = torch.zeros(g.ny * g.nx, dtype=torch.long)
        out[pillars.pillar_cell] = pillars.points_per_pillar
        return out.view(g.ny, g.nx).numpy()

    before, after = counts(points), counts(transform_points(points, invert(T)))
    xs = g.x_range[0] + (np.arange(g.nx) + 0.5) * g.cell
    ys = g.y_range[0] + (np.arange(g.ny) + 0.5) * g.cell
    cx, cy = np.meshgrid(xs, ys)  # original pillar centres -> turned frame
    centres = np.stack([cx.ravel(), cy.ravel(), np.zeros(cx.size)], axis=1) @ invert(T)[:3, :3].T
    col = np.floor((centres[:, 0] - g.x_range[0]) / g.cell).astype(int)
    row = np.floor((centres[:, 1] - g.y_range[0]) / g.cell).astype(int)
    ok = (col >= 0) & (col < g.nx) & (row >= 0) & (row < g.ny)
    # A point within float rounding of a cell edge may fall on either side once turned: leave its pillar out.
    fx, fy = (points[:, 0] - g.x_range[0]) / g.cell, (points[:, 1] - g.y_range[0]) / g.cell
    edge = (np.abs(fx - np.round(fx)) < 1e-4) | (np.abs(fy - np.round(fy)) < 1e-4)
    inside = edge & (fx >= 0) & (fx < g.nx) & (fy >= 0) & (fy < g.ny)
    ok[np.floor(fy[inside]).astype(int) * g.nx + np.floor(fx[inside]).astype(int)] = False
    assert (before.ravel()[ok] > 0).sum() > 300
    np.testing.assert_array_equal(before.ravel()[ok], after[row[ok], col[ok]])


@pytest.mark.parametrize("theta", TURNS)
def test_late_path_turn_about_the_origin_is_consistent(setup, theta):
    detector, points, _, ref = setup
    T = turn_about(theta, ORIGIN)
    _, via_boxes, _, _ = _paths(detector, points, T)
    r = _compare(ref, via_boxes, _region(ref.boxes, T, detector.cfg.grid, ORIGIN))
    assert r["ref"] >= MIN_REFERENCE, r
    assert r["share"] >= LATE_MIN_MATCHED, r
    assert r["centre"] <= LATE_MAX_CENTRE_M, r
    assert r["yaw"] <= LATE_MAX_YAW_DEG, r
    assert r["score"] <= LATE_MAX_SCORE, r


@pytest.mark.parametrize("theta", TURNS)
def test_map_path_turn_loses_most_matches(setup, theta):
    detector, points, _, ref = setup
    T = turn_about(theta, ORIGIN)
    via_map, via_boxes, turned, warped = _paths(detector, points, T)
    nearest, _ = warp_to_receiver(turned, T, detector.cfg.grid, mode="nearest")
    assert torch.equal(nearest, warped)  # an exact cell copy: nothing is lost to resampling
    region = _region(ref.boxes, T, detector.cfg.grid, ORIGIN)
    late, early = _compare(ref, via_boxes, region), _compare(ref, via_map, region)
    assert late["ref"] >= MIN_REFERENCE and late["matched"] > 0, late
    assert early["matched"] <= MAP_MAX_SHARE_OF_LATE * late["matched"], (
        f"warped-back map matches {early['matched']} of {early['ref']} boxes against the boxes path's "
        f"{late['matched']}: the map got rotation-equivariant, update the bound and docs/benchmarks.md")


def test_map_path_whole_cell_shift_is_consistent(setup):
    """Control: a pure translation by whole map cells keeps the map path as good as the boxes path."""
    detector, points, _, ref = setup
    T = shift_x(SHIFT_M)
    via_map, via_boxes, _, _ = _paths(detector, points, T)
    region = _region(ref.boxes, T, detector.cfg.grid, ORIGIN)
    early, late = _compare(ref, via_map, region), _compare(ref, via_boxes, region)
    assert early["ref"] >= MIN_REFERENCE, early
    assert early["matched"] == late["matched"], (early, late)
    assert early["share"] >= SHIFT_MIN_MATCHED, early


@pytest.mark.parametrize("theta", TURNS)
def test_fused_network_reads_turned_maps(setup, theta):
    """The network trained with warped sender maps in the loop keeps what the warp turns."""
    _, points, _, _ = setup
    fused = load_detector("fcooper")
    ref = _decode(fused, _encode(fused, points))
    T = turn_about(theta, ORIGIN)
    via_map, via_boxes, _, _ = _paths(fused, points, T)
    region = _region(ref.boxes, T, fused.cfg.grid, ORIGIN)
    late, early = _compare(ref, via_boxes, region), _compare(ref, via_map, region)
    assert late["ref"] >= MIN_REFERENCE and late["matched"] > 0, late
    assert early["matched"] >= FUSED_MIN_SHARE_OF_LATE * late["matched"], (early, late)
