"""Free-space plausibility check: a dense-sampling oracle, hand-built scenes, filtering, sender flags, config."""
from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from coff.data.types import Detections
from coff.fusion.defence import (RULES, DefenceConfig, filter_detections, flag_senders, free_space_refuted,
                                 points_by_azimuth, rays_through_boxes)
from coff.fusion.warp import coverage_masks
from coff.geometry.grid import BEVGrid

CFG = DefenceConfig()
GROUND = -1.8
CAR = (4.5, 1.9, 1.6)  # l, w, h


# ---------------------------------------------------------------------------------------------
# Oracle: sample every ray densely and decide from the samples, perturbing every threshold.
# ---------------------------------------------------------------------------------------------

EPS = 0.05  # metres: thresholds are moved by this both ways; a pair whose answer changes is skipped
SAMPLES = 1500


def band(box: np.ndarray, cfg: DefenceConfig) -> tuple[np.ndarray, np.ndarray]:
    bottom, h = box[..., 2] - box[..., 5] / 2, box[..., 5]
    return bottom + cfg.z_margin_m, np.minimum(bottom + h - cfg.z_margin_m, bottom + cfg.solid_fraction * h)


def oracle(boxes: np.ndarray, points: np.ndarray, cfg: DefenceConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P,) through, reach and ambiguous flags of (box, ray) pairs, decided on samples along each ray."""
    m = cfg.margin_m
    L = np.hypot(points[:, 0], points[:, 1])
    u = np.linspace(0.0, 1.0, SAMPLES)[None] * (1.0 + (m + 0.3) / L)[:, None]  # (P, S), a bit past p
    t = u * L[:, None]
    X, Y, Z = (u * points[:, k:k + 1] for k in range(3))
    c, s = np.cos(boxes[:, 6:7]), np.sin(boxes[:, 6:7])
    along = np.abs(c * (X - boxes[:, 0:1]) + s * (Y - boxes[:, 1:2]))
    across = np.abs(-s * (X - boxes[:, 0:1]) + c * (Y - boxes[:, 1:2]))
    z_lo, z_hi = (v[:, None] for v in band(boxes, cfg))
    a, b = boxes[:, 3:4] / 2, boxes[:, 4:5] / 2
    answers = []
    for d_foot, d_band, d_margin in itertools.product((-EPS, EPS), repeat=3):
        inner = (along <= a - m + d_foot) & (across <= b - m + d_foot) & (a - m + d_foot > 0) & (b - m + d_foot > 0)
        full = (along <= a + d_foot) & (across <= b + d_foot)
        in_band = (Z >= z_lo - d_band) & (Z <= z_hi + d_band)
        if cfg.rule == "carve":
            through = (inner & in_band & (t < (L - m - d_margin)[:, None])).any(axis=1)
            reach = (full & in_band & (t <= (L + m + d_margin)[:, None])).any(axis=1)
        else:
            ok = (t < (L - m - d_margin)[:, None]) & in_band
            through = inner.any(axis=1) & np.where(inner, ok, True).all(axis=1)
            first = np.argmax(full, axis=1)  # the first sample inside the full footprint: t_in
            rows = np.arange(len(L))
            hit = (full.any(axis=1) & (t[rows, first] <= L + m + d_margin) & in_band[rows, first])
            reach = through | hit
        answers.append((through, reach))
    through = np.stack([a[0] for a in answers])
    reach = np.stack([a[1] for a in answers])
    ambiguous = (through.any(0) != through.all(0)) | (reach.any(0) != reach.all(0))
    return through[0], reach[0], ambiguous


def wedge(box: np.ndarray) -> tuple[float, float]:
    """Azimuth span (lo, hi) of a box's footprint around its centre's azimuth (origin outside)."""
    l, w, yaw = box[3], box[4], box[6]
    cx, cy = box[0], box[1]
    centre = math.atan2(cy, cx)
    rel = []
    for sl, sw in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        x = cx + sl * l / 2 * math.cos(yaw) - sw * w / 2 * math.sin(yaw)
        y = cy + sl * l / 2 * math.sin(yaw) + sw * w / 2 * math.cos(yaw)
        rel.append((math.atan2(y, x) - centre + math.pi) % (2 * math.pi) - math.pi)
    return centre + min(rel), centre + max(rel)


def sector_scene(rng: np.random.Generator, n_rays: int = 250) -> tuple[np.ndarray, list[np.ndarray]]:
    """12 boxes, one per 30-degree sector (sector 6 straddles +-pi), and rays aimed into each sector only.

    A ray's xy is a segment at one azimuth, so the rays of one sector can cross no other sector's box.
    """
    boxes, rays = [], []
    for k in range(12):
        theta = k * math.pi / 6  # sector centres 0, 30, ..., 330 degrees
        while True:
            d = rng.uniform(14.0, 32.0)
            l, w, h = rng.uniform(3.0, 5.5), rng.uniform(1.4, 2.4), rng.uniform(1.3, 2.6)
            on_ground = rng.random() < 0.6
            z = GROUND + h / 2 if on_ground else rng.uniform(-2.0, 0.8)
            az = theta + rng.uniform(-0.05, 0.05)
            box = np.array([d * math.cos(az), d * math.sin(az), z, l, w, h, rng.uniform(-math.pi, math.pi)])
            lo, hi = wedge(box)
            lo_rel, hi_rel = ((v - theta + math.pi) % (2 * math.pi) - math.pi for v in (lo, hi))
            if lo_rel - 0.03 > -math.pi / 12 and hi_rel + 0.03 < math.pi / 12:
                break
        azimuth = rng.uniform(lo - 0.03, hi + 0.03, n_rays)
        reach_l = rng.uniform(0.6 * d, d + 14.0, n_rays)
        bottom, top = z - h / 2, z + h / 2
        z_at_box = rng.uniform(bottom - 0.4, top + 0.4, n_rays)
        pz = z_at_box * reach_l / d
        ground = rng.random(n_rays) < 0.15  # some rays end on the ground wherever the slope takes them
        pz[ground] = GROUND
        boxes.append(box)
        rays.append(np.stack([reach_l * np.cos(azimuth), reach_l * np.sin(azimuth), pz,
                              np.zeros(n_rays)], axis=1).astype(np.float32))
    return np.array(boxes), rays


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("solid", [0.45, 1.0])
def test_counts_match_dense_sampling_oracle(rule, solid):
    cfg = dataclasses.replace(CFG, rule=rule, solid_fraction=solid)
    rng = np.random.default_rng(7 if rule == "carve" else 8)  # two different scenes
    boxes, rays = sector_scene(rng)
    expected_through, expected_reach, kept = [], [], []
    for box, pts in zip(boxes, rays):
        through, reach, ambiguous = oracle(np.repeat(box[None], len(pts), axis=0), pts[:, :3].astype(np.float64), cfg)
        assert ambiguous.mean() < 0.25
        kept.append(pts[~ambiguous])
        expected_through.append(int(through[~ambiguous].sum()))
        expected_reach.append(int(reach[~ambiguous].sum()))
    all_points = np.concatenate(kept)
    rng.shuffle(all_points)  # the input order is irrelevant
    through, reach = rays_through_boxes(all_points, boxes, cfg)
    np.testing.assert_array_equal(through, expected_through)
    np.testing.assert_array_equal(reach, expected_reach)
    # The scene is not trivial: many rays pass, more reach, and reaching without passing happens.
    assert sum(expected_through) > 150 and sum(expected_reach) > sum(expected_through) + 40
    # A box alone against its own rays gives the same counts (no interaction through the batching).
    for k in (0, 6):
        alone = rays_through_boxes(kept[k], boxes[k:k + 1], cfg)
        assert (alone[0][0], alone[1][0]) == (expected_through[k], expected_reach[k])


@pytest.mark.parametrize("rule", RULES)
def test_oracle_when_the_sensor_is_inside_the_box(rule):
    cfg = dataclasses.replace(CFG, rule=rule, solid_fraction=1.0)
    rng = np.random.default_rng(3)
    box = np.array([0.8, -0.5, 0.0, 6.0, 3.0, 3.0, 0.4])  # holds the origin and spans z = 0
    az, L = rng.uniform(-math.pi, math.pi, 400), rng.uniform(1.0, 20.0, 400)
    pts = np.stack([L * np.cos(az), L * np.sin(az), rng.uniform(-2.0, 2.0, 400)], axis=1)
    through, reach, ambiguous = oracle(np.repeat(box[None], len(pts), axis=0), pts, cfg)
    got = rays_through_boxes(pts[~ambiguous], box[None], cfg)
    assert (got[0][0], got[1][0]) == (through[~ambiguous].sum(), reach[~ambiguous].sum())
    assert through[~ambiguous].sum() > 20


# ---------------------------------------------------------------------------------------------
# Hand-built scenes with known answers.
# ---------------------------------------------------------------------------------------------

def car(x: float, y: float, yaw: float = 0.0, size=CAR, z: float | None = None) -> np.ndarray:
    l, w, h = size
    return np.array([x, y, GROUND + h / 2 if z is None else z, l, w, h, yaw])


def rays(end_x, end_y, end_z) -> np.ndarray:
    end_x, end_y, end_z = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (end_x, end_y, end_z)))
    return np.stack([end_x, end_y, end_z, np.zeros_like(end_x)], axis=1).astype(np.float32)


def fan(distance: float, height_at: float, at: float, n: int = 10, half_width: float = 0.5,
        centre_az: float = 0.0) -> np.ndarray:
    """n rays in a fan around ``centre_az`` ending at xy range ``distance``, at ``height_at`` when at range ``at``."""
    az = centre_az + np.linspace(-half_width, half_width, n) / at
    z = height_at * distance / at
    return rays(distance * np.cos(az), distance * np.sin(az), np.full(n, z))


BOX = car(20.0, 0.0)  # near face at x = 17.75, far face at 22.25, solid band z in [-1.6, -1.08]
MID = -1.34  # the band's middle


@pytest.mark.parametrize("rule", RULES)
def test_rays_through_a_box_to_a_wall_beyond_refute_it(rule):
    cfg = dataclasses.replace(CFG, rule=rule)
    pts = fan(25.0, MID, at=20.0)  # a wall at 25 m, 0.125 m above the ground
    through, reach = rays_through_boxes(pts, BOX[None], cfg)
    assert (through[0], reach[0]) == (10, 10)
    assert free_space_refuted(pts, BOX[None], cfg).tolist() == [True]


@pytest.mark.parametrize("rule", RULES)
def test_rays_ending_on_the_near_face_are_a_real_car(rule):
    cfg = dataclasses.replace(CFG, rule=rule)
    az = np.linspace(-0.5, 0.5, 10) / 17.75
    pts = rays(17.75 * np.ones(10), 17.75 * np.tan(az), np.full(10, MID * 17.75 / 20))  # returns on x = 17.75
    through, reach = rays_through_boxes(pts, BOX[None], cfg)
    assert (through[0], reach[0]) == (0, 10)
    assert not free_space_refuted(pts, BOX[None], cfg)[0]
    # A real car seen with a few of its rays through it (e.g. a gap) is still a real car: 3 of 13.
    mixed = np.concatenate([pts, fan(25.0, MID, at=20.0, n=3)])
    through, reach = rays_through_boxes(mixed, BOX[None], cfg)
    assert (through[0], reach[0]) == (3, 13)
    assert not free_space_refuted(mixed, BOX[None], cfg)[0]


@pytest.mark.parametrize("rule", RULES)
def test_rays_over_the_roof_do_not_reach_the_box(rule):
    cfg = dataclasses.replace(CFG, rule=rule)
    pts = fan(40.0, 0.0, at=20.0)  # horizontal rays at the sensor's height, roof at -0.2
    assert [int(v[0]) for v in rays_through_boxes(pts, BOX[None], cfg)] == [0, 0]


@pytest.mark.parametrize("rule", RULES)
def test_rays_above_the_solid_band_count_only_for_the_whole_box(rule):
    # Over the bonnet: 1.2 m above the ground, inside the box (1.6 m) but above its body (0.72 m).
    pts = fan(25.0, GROUND + 1.2, at=20.0)
    body_only = dataclasses.replace(CFG, rule=rule)
    assert [int(v[0]) for v in rays_through_boxes(pts, BOX[None], body_only)] == [0, 0]
    whole = dataclasses.replace(CFG, rule=rule, solid_fraction=1.0)
    assert [int(v[0]) for v in rays_through_boxes(pts, BOX[None], whole)] == [10, 10]


@pytest.mark.parametrize("rule", RULES)
def test_rays_to_the_ground_before_the_box_do_not_reach_it(rule):
    cfg = dataclasses.replace(CFG, rule=rule)
    pts = fan(12.0, GROUND, at=12.0, n=50, half_width=1.0)
    pts = np.concatenate([pts, fan(17.0, GROUND, at=17.0, n=50, half_width=1.0)])  # 0.75 m before the face
    assert [int(v[0]) for v in rays_through_boxes(pts, BOX[None], cfg)] == [0, 0]


def test_rays_ending_on_the_ground_inside_a_fake_are_carved():
    """Steep rays that enter the body band and end on the road inside the box: carve counts them."""
    box = car(9.0, 0.0)  # near face 6.75, far face 11.25
    pts = fan(8.5, GROUND, at=8.5, n=10, half_width=0.5)  # ground inside the footprint
    pts[:, 2] = GROUND  # height at the near face: -1.8 * 6.75 / 8.5 = -1.43, inside the band
    carve = rays_through_boxes(pts, box[None], dataclasses.replace(CFG, rule="carve"))
    traverse = rays_through_boxes(pts, box[None], dataclasses.replace(CFG, rule="traverse"))
    assert [int(v[0]) for v in carve] == [10, 10]
    assert [int(v[0]) for v in traverse] == [0, 10]


@pytest.mark.parametrize("rule", RULES)
def test_a_box_behind_the_sensor(rule):
    cfg = dataclasses.replace(CFG, rule=rule)
    behind = car(-20.0, 3.0, yaw=0.2)
    ahead = fan(25.0, MID, at=20.0, centre_az=math.atan2(3.0, 20.0))  # the mirror image, in front
    back = fan(25.0, MID, at=20.0, centre_az=math.atan2(3.0, -20.0))
    assert [int(v[0]) for v in rays_through_boxes(ahead, behind[None], cfg)] == [0, 0]
    assert rays_through_boxes(back, behind[None], cfg)[0][0] == 10
    assert free_space_refuted(np.concatenate([ahead, back]), behind[None], cfg).tolist() == [True]


@pytest.mark.parametrize("rule", RULES)
def test_azimuth_wrap_around_at_pi(rule):
    cfg = dataclasses.replace(CFG, rule=rule)
    box = car(-20.0, 0.0, yaw=math.pi)  # straddles azimuth +-pi
    pts = fan(25.0, MID, at=20.0, n=10, centre_az=math.pi)  # 5 rays at y > 0, 5 at y < 0
    assert (pts[:, 1] > 0).sum() == 5 and (pts[:, 1] < 0).sum() == 5
    through, reach = rays_through_boxes(pts, box[None], cfg)
    assert (through[0], reach[0]) == (10, 10)
    for n_bins in (1, 7, 1024, 4096):  # any binning, the wrapped wedge is complete
        assert rays_through_boxes(points_by_azimuth(pts, n_bins), box[None], cfg)[0][0] == 10


@pytest.mark.parametrize("rule", RULES)
def test_rotated_boxes(rule):
    cfg = dataclasses.replace(CFG, rule=rule, solid_fraction=1.0)
    # Horizontal rays at offsets -2.4, -1.8, ..., 2.4 m at 20 m; the boxes' band holds z = 0.
    pts = fan(30.0, 0.0, at=20.0, n=9, half_width=2.4)
    # Yawed 90 degrees the shrunk footprint spans +-(4.5 / 2 - 0.3) = +-1.95 m across the rays: 7 pass.
    turned = car(20.0, 0.0, yaw=math.pi / 2, z=0.5)
    assert [int(v[0]) for v in rays_through_boxes(pts, turned[None], cfg)] == [7, 7]
    # Along x it spans +-(1.9 / 2 - 0.3) = +-0.65 m: offsets -0.6, 0 and 0.6 pass (0.6 leaves by the side).
    straight = car(20.0, 0.0, yaw=0.0, z=0.5)
    assert [int(v[0]) for v in rays_through_boxes(pts, straight[None], cfg)] == [3, 3]
    # Yawed 45 degrees the shrunk footprint's corners lie at (20 -+ 0.92, -+1.84): the ray at -0.09 rad
    # is at y = -1.72 at x = 19.08 (inside), the one at +0.09 at y = 1.89 at x = 20.92 (outside): 6 pass.
    diagonal = car(20.0, 0.0, yaw=math.pi / 4, z=0.5)
    assert rays_through_boxes(pts, diagonal[None], cfg)[0][0] == 6
    # Turning the whole scene about the sensor's z axis changes nothing, across the wrap too.
    rng = np.random.default_rng(1)
    boxes = np.array([car(15.0, 6.0, yaw=0.7), car(-12.0, -9.0, yaw=-2.0), car(-25.0, 1.0, yaw=1.2),
                      car(18.0, -12.0, yaw=2.9, z=0.0)])
    az, L = rng.uniform(-math.pi, math.pi, 20000), rng.uniform(2.0, 45.0, 20000)
    pts = rays(L * np.cos(az), L * np.sin(az), rng.uniform(-1.8, 0.3, 20000))
    base = rays_through_boxes(pts, boxes, cfg)
    for phi in (0.3, math.pi / 2, 2.5, -1.9):
        c, s = math.cos(phi), math.sin(phi)
        moved_pts = pts.copy()
        moved_pts[:, 0], moved_pts[:, 1] = c * pts[:, 0] - s * pts[:, 1], s * pts[:, 0] + c * pts[:, 1]
        moved = boxes.copy()
        moved[:, 0], moved[:, 1] = c * boxes[:, 0] - s * boxes[:, 1], s * boxes[:, 0] + c * boxes[:, 1]
        moved[:, 6] = boxes[:, 6] + phi
        got = rays_through_boxes(moved_pts, moved, cfg)
        # Float32 rounding may move a ray that grazes an edge: allow one ray in a thousand.
        for a, b in zip(base, got):
            assert np.all(np.abs(a - b) <= 1 + a // 1000)
    assert base[0].min() > 0


def test_index_reuse_and_degenerate_inputs():
    rng = np.random.default_rng(2)
    pts = rays(rng.uniform(-40, 40, 3000), rng.uniform(-40, 40, 3000), rng.uniform(-1.8, 0.5, 3000))
    pts = np.concatenate([pts, rays([0.0, np.nan], [0.0, 1.0], [-1.0, -1.0])])  # on the z axis, NaN: ignored
    boxes = np.array([car(10.0, 5.0), car(-8.0, -20.0, yaw=1.0)])
    index = points_by_azimuth(pts)
    assert len(index) == 3000
    np.testing.assert_array_equal(np.sort(index.order), np.arange(3000))
    for a, b in zip(rays_through_boxes(pts, boxes, CFG), rays_through_boxes(index, boxes, CFG)):
        np.testing.assert_array_equal(a, b)
    empty = rays_through_boxes(index, np.zeros((0, 7)), CFG)
    assert [v.shape for v in empty] == [(0,), (0,)]
    none = rays_through_boxes(np.zeros((0, 4), dtype=np.float32), boxes, CFG)
    assert [v.tolist() for v in none] == [[0, 0], [0, 0]]
    broken = np.concatenate([boxes, np.full((1, 7), np.nan)])
    with np.errstate(all="raise"):  # no NaN reaches the maths
        got = rays_through_boxes(index, broken, CFG)
    for a, b in zip(got, rays_through_boxes(index, boxes, CFG)):
        np.testing.assert_array_equal(a, np.append(b, 0))
    with pytest.raises(ValueError, match="boxes"):
        rays_through_boxes(pts, np.zeros((2, 6)), CFG)
    with pytest.raises(ValueError, match="points"):
        points_by_azimuth(np.zeros((5, 2)))


# ---------------------------------------------------------------------------------------------
# filter_detections and flag_senders.
# ---------------------------------------------------------------------------------------------

def test_filter_detections_keeps_low_scores_and_weakly_refuted_boxes():
    fake_far = car(20.0, 0.0)
    fake_left = car(20.0, 8.0)
    fake_weak = car(20.0, -8.0)
    real = car(12.0, 15.0)
    pts = np.concatenate([
        fan(25.0, MID, at=20.0),  # 10 rays through fake_far
        fan(25.0, MID, at=20.0, centre_az=math.atan2(8.0, 20.0)),  # 10 through fake_left
        fan(25.0, MID, at=20.0, n=2, centre_az=math.atan2(-8.0, 20.0)),  # only 2 through fake_weak
        fan(math.hypot(12.0, 15.0) - 1.2, MID, at=math.hypot(12.0, 15.0), n=20, half_width=1.5,
            centre_az=math.atan2(15.0, 12.0)),  # returns on the real car's near side
    ])
    dets = Detections(np.stack([fake_far, fake_left, fake_weak, real]), np.array([0.9, 0.01, 0.8, 0.7]))
    assert free_space_refuted(pts, dets.boxes, CFG).tolist() == [True, True, False, False]
    kept, removed = filter_detections(dets, points_by_azimuth(pts), CFG)
    assert removed.tolist() == [True, False, False, False]  # fake_left scores below min_score: unchecked
    np.testing.assert_array_equal(kept.boxes, dets.boxes[1:])
    np.testing.assert_array_equal(kept.scores, [0.01, 0.8, 0.7])
    # Two rays refute with min_rays = 2; a disabled check removes nothing.
    assert filter_detections(dets, pts, dataclasses.replace(CFG, min_rays=2))[1].tolist() == [True, False, True, False]
    kept, removed = filter_detections(dets, pts, dataclasses.replace(CFG, enabled=False))
    assert not removed.any() and len(kept) == 4
    kept, removed = filter_detections(Detections(np.zeros((0, 7)), np.zeros(0)), pts, CFG)
    assert len(kept) == 0 and removed.shape == (0,)


def test_min_fraction_needs_a_share_of_the_reaching_rays():
    pts = np.concatenate([fan(25.0, MID, at=20.0, n=4),  # 4 through
                          rays(np.full(12, 17.75), np.linspace(-0.5, 0.5, 12), np.full(12, MID * 17.75 / 20))])
    through, reach = rays_through_boxes(pts, BOX[None], CFG)
    assert (through[0], reach[0]) == (4, 16)  # a share of 0.25
    assert not free_space_refuted(pts, BOX[None], CFG)[0]
    assert free_space_refuted(pts, BOX[None], dataclasses.replace(CFG, min_fraction=0.25))[0]


SMALL = BEVGrid(x_range=(0.0, 8.0), y_range=(-4.0, 4.0), cell=0.5, stride=2)  # map (8, 8), 1 m cells


def at(x: float, y: float) -> np.ndarray:
    return car(x, y)


def test_flag_senders_counts_refuted_boxes_in_each_coverage():
    H, W = SMALL.map_shape
    assert (H, W) == (8, 8)
    left = np.zeros((H, W), dtype=bool)
    left[:, :4] = True  # x in [0, 4)
    everywhere = np.ones((H, W), dtype=bool)
    nowhere = np.zeros((H, W), dtype=bool)
    removed = np.stack([at(0.5, 0.5), at(3.9, -3.9), at(6.0, 2.0), at(20.0, 0.0)])  # the last is off the grid
    cfg = dataclasses.replace(CFG, max_conflicts=2)
    assert flag_senders(removed, [left, everywhere, nowhere], SMALL, cfg) == [True, True, False]
    cfg3 = dataclasses.replace(CFG, max_conflicts=3)
    assert flag_senders(removed, [left, everywhere, nowhere], SMALL, cfg3) == [False, True, False]
    one = dataclasses.replace(CFG, max_conflicts=1)
    assert flag_senders(removed[:1], [left, everywhere], SMALL, one) == [True, True]
    assert flag_senders(np.zeros((0, 7)), [left], SMALL, cfg) == [False]
    assert flag_senders(removed, [], SMALL, cfg) == []
    assert flag_senders(removed, [everywhere], SMALL, dataclasses.replace(cfg, enabled=False)) == [False]
    # A centre on a cell edge belongs to the cell above it, like the grid's [x_min, x_max) range.
    edge = np.zeros((H, W), dtype=bool)
    edge[4, 4] = True  # x in [4, 5), y in [0, 1)
    assert flag_senders(np.stack([at(4.0, 0.0)]), [edge], SMALL, dataclasses.replace(CFG, max_conflicts=1)) == [True]
    with pytest.raises(ValueError, match="coverage"):
        flag_senders(removed, [np.ones((4, 4), dtype=bool)], SMALL, cfg)


def test_flag_senders_with_warp_coverage():
    # Sender 0 sits 4 m ahead of the receiver and looks the same way: it covers x >= 4 only.
    ahead = np.identity(4)
    ahead[0, 3] = 4.0
    masks = coverage_masks([np.identity(4), ahead], SMALL)
    removed = np.stack([at(1.5, 0.0), at(2.5, 1.0), at(6.5, -1.0)])
    cfg = dataclasses.replace(CFG, max_conflicts=2)
    assert flag_senders(removed, list(masks), SMALL, cfg) == [True, False]
    assert flag_senders(removed, list(masks), SMALL, dataclasses.replace(CFG, max_conflicts=1)) == [True, True]


# ---------------------------------------------------------------------------------------------
# Config validation.
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("field, value", [
    ("enabled", 1), ("enabled", "yes"),
    ("min_rays", 0), ("min_rays", 2.5), ("min_rays", True),
    ("max_conflicts", 0), ("max_conflicts", -1), ("max_conflicts", "3"),
    ("min_fraction", -0.1), ("min_fraction", 1.5), ("min_fraction", float("nan")),
    ("min_score", 1.01), ("min_score", None),
    ("solid_fraction", 2.0),
    ("margin_m", -0.1), ("margin_m", float("inf")), ("margin_m", float("nan")),
    ("z_margin_m", -1.0), ("z_margin_m", "0.2"),
    ("rule", "magic"),
])
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"DefenceConfig.{field}"):
        DefenceConfig(**{field: value})


def test_config_defaults_and_edges_are_valid():
    cfg = DefenceConfig()
    assert (cfg.enabled, cfg.min_rays, cfg.min_fraction, cfg.margin_m, cfg.z_margin_m, cfg.min_score,
            cfg.max_conflicts, cfg.rule) == (True, 3, 0.3, 0.3, 0.2, 0.05, 3, "traverse")
    DefenceConfig(min_fraction=0.0, min_score=1.0, margin_m=0.0, z_margin_m=0, min_rays=np.int64(2),
                  solid_fraction=1.0, rule="carve", enabled=False)
