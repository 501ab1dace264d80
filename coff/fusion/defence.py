"""Receiver-side plausibility check of fused detections against the receiver's own free space.

A real car blocks the receiver's laser rays.  When many of the receiver's rays pass *through* a
detected box -- entering and leaving its footprint at heights inside its vertical extent and hitting
something beyond it -- the box is contradicted by free space: a spoofed object, an adversarial or
stale feature map, or a sender with a wrong pose.  No retraining is needed; the check only uses the
receiver's point cloud (sensor frame, LiDAR at the origin, see :mod:`coff.geometry.conventions`).

Geometry of one ray: the segment from the origin ``(0, 0, 0)`` to a return ``p``.  With ``L = |p_xy|``
and ``t`` the horizontal distance along the ray, the ray's height is ``z(t) = p_z * t / L``.  A box's
*solid volume* is its footprint times the height band ``[z_lo, z_hi] = [bottom + z_margin,
min(top - z_margin, bottom + solid_fraction * h)]``: the lower part of a vehicle that no ray can cross
(``solid_fraction`` = 1 gives the whole box less ``z_margin``; the default 0.45 keeps to a car's body,
because rays pass a real car above it -- over the bonnet and boot, beside a narrower cabin, through
glass: on simulated cars the whole box height refutes 3-5 % of the real cars with "traverse" and
15-17 % with "carve", see bench/defence.py).  The *inner* volume is the solid volume with the
footprint shrunk by ``margin_m`` on every side.  Two rules (``DefenceConfig.rule``) say which rays
contradict a box:

* ``"traverse"`` (default): a ray **passes through** when its 2D segment crosses the shrunk footprint
  with ``t_in < t_out`` (slab method in the box frame, ``t_in`` clamped to 0), it ends beyond the exit
  (``L > t_out + margin_m``) and its heights at ``t_in`` and ``t_out`` (so on the whole chord) lie in
  the band; it **reaches** the box when it passes through or, on the full footprint,
  ``L >= t_in - margin_m`` and its height at ``t_in`` lies in the band.
* ``"carve"``, free-space carving: a ray proves the space before its return free, so it **passes
  through** the box when its free part ``t in [0, L - margin_m)`` enters the inner volume, and it
  **reaches** the box when, prolonged ``margin_m`` past its return (``t <= L + margin_m``), it enters
  the solid volume of the full footprint.  It also counts rays that end on the ground inside a fake
  box (near fakes, whose rays slope steeply, are caught more often), but a real car's returns count
  against its box once the box sits more than ``2 * margin_m`` in front of the car, so imprecise
  honest boxes are refuted more often (bench/defence.py, column "jit").

In both, the full footprint and the ``margin_m`` tolerance in "reaches" make a return on a real car's
near face count as reaching it (not passing), so the share ``through / reaching`` of a real car stays
small, while rays that end on the ground before the box or pass over the band neither pass nor reach.
A box is refuted when at least ``min_rays`` rays pass through it and they are at least
``min_fraction`` of the rays that reach it.

Speed: :func:`points_by_azimuth` sorts the points once per frame by (azimuth bin, elevation) into a
:class:`RayIndex`; each box then gathers, with vectorised ``searchsorted`` calls, only the returns in
its azimuth wedge (wrapping at +-pi) whose elevation ``atan2(p_z, L)`` lets the ray's height be in the
band somewhere over the footprint (``z_lo / t <= p_z / L <= z_hi / t`` for some ``t`` between the
footprint's nearest and farthest distance; no other ray can pass through or reach the box), and
every (box, ray) pair is tested at once in numpy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from coff.data.types import Detections
from coff.geometry.boxes import check_boxes
from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import fit_rigid_2d
from coff.model.codec import occupied_columns

RULES = ("traverse", "carve")
N_BINS = 1024  # azimuth bins of a RayIndex (0.35 deg each)
_ELEV_BITS = 17  # elevation steps in the sort key: pi / 2**17 = 2.4e-5 rad
_R_MIN = 1e-6  # returns closer than this to the z axis (in xy) cannot cross a footprint: dropped
_ANGLE_PAD = 1e-5  # radians added on both sides of a box's wedge against rounding


@dataclass(frozen=True)
class DefenceConfig:
    """The receiver's defence: the free-space plausibility check's thresholds (module docstring), and
    whether the agreement gate corrects poses."""

    enabled: bool = True
    # the agreement gate refits a sender's claimed pose on the cars both see (sender_agreement)
    correct_pose: bool = True
    min_rays: int = 3  # rays through a box that refute it ...
    min_fraction: float = 0.3  # ... and the share of the rays reaching the box that pass through it
    margin_m: float = 0.3  # a ray must hit at least this far beyond the far side; the footprint shrinks by this
    z_margin_m: float = 0.2  # the ray's height inside the box must be this far from its bottom and top
    min_score: float = 0.05  # boxes below this score are not checked (kept as they are)
    max_conflicts: int = 3  # a sender whose overlap holds this many refuted boxes in a frame is implausible
    # Share of the box's height, from its bottom, that a real vehicle fills solidly (its body): only
    # heights in [bottom + z_margin, min(top - z_margin, bottom + solid_fraction * h)] count; 1.0 is
    # the whole box (module docstring).
    solid_fraction: float = 0.45
    rule: str = "traverse"  # "traverse" (in, out and beyond) or "carve" (free space before each return)

    def __post_init__(self):
        if self.rule not in RULES:
            raise ValueError(f"DefenceConfig.rule must be one of {RULES}, got {self.rule!r}")
        for name in ("enabled", "correct_pose"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"DefenceConfig.{name} must be a bool, got {getattr(self, name)!r}")
        for name in ("min_rays", "max_conflicts"):
            value = getattr(self, name)
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"DefenceConfig.{name} must be an integer >= 1, got {value!r}")
        for name in ("min_fraction", "min_score", "solid_fraction"):
            value = getattr(self, name)
            if not _is_real(value) or not 0.0 <= value <= 1.0:
                raise ValueError(f"DefenceConfig.{name} must lie in [0, 1], got {value!r}")
        for name in ("margin_m", "z_margin_m"):
            value = getattr(self, name)
            if not _is_real(value) or not math.isfinite(value) or value < 0:
                raise ValueError(f"DefenceConfig.{name} must be a finite number >= 0, got {value!r}")


def _is_real(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_)) \
        and not math.isnan(value)


@dataclass(frozen=True, eq=False)
class RayIndex:
    """A frame's returns sorted by (azimuth bin, elevation); build it once with :func:`points_by_azimuth`.

    ``xyzr`` holds x, y, z and the xy range ``L`` of every kept return as rows (4, N) float32;
    ``order`` maps them back to the input rows.  Returns with a non-finite coordinate or ``L`` < 1e-6 m
    are left out (they can cross no footprint).
    """

    xyzr: np.ndarray  # (4, N) float32
    key: np.ndarray  # (N,) int32 ascending: bin << _ELEV_BITS | elevation code
    order: np.ndarray  # (N,) int64 rows of the input points
    n_bins: int

    def __len__(self) -> int:
        return self.xyzr.shape[1]


def _azimuth_bin(angle: np.ndarray, n_bins: int) -> np.ndarray:
    """Bin of angles in [-pi, pi] (unclipped: angles outside give bins outside [0, n_bins))."""
    return np.floor((angle + math.pi) * (n_bins / (2 * math.pi))).astype(np.int64)


def points_by_azimuth(points: np.ndarray, n_bins: int = N_BINS) -> RayIndex:
    """Sort a frame's (P, >=3) points by azimuth bin, then elevation, for the ray tests (once per frame).

    ``n_bins`` azimuth bins (default 1024) trade the number of searches against the returns gathered
    outside a box's wedge; the counts do not depend on it.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must have shape (P, >=3), got {points.shape}")
    if not 1 <= int(n_bins) < 1 << (31 - _ELEV_BITS):
        raise ValueError(f"n_bins must lie in [1, {(1 << (31 - _ELEV_BITS)) - 1}], got {n_bins}")
    n_bins = int(n_bins)
    x, y, z = (points[:, k].astype(np.float32, copy=False) for k in range(3))
    rng = np.hypot(x, y)
    keep = np.isfinite(x + y + z) & (rng >= _R_MIN)  # a sum is finite only if every term is
    if keep.all():
        keep = None
    else:
        keep = np.flatnonzero(keep)
        x, y, z, rng = x[keep], y[keep], z[keep], rng[keep]
    az_bin = _azimuth_bin(np.arctan2(y, x).astype(np.float64), n_bins)
    np.clip(az_bin, 0, n_bins - 1, out=az_bin)
    key = (az_bin.astype(np.int32) << _ELEV_BITS) | _elevation_code(np.arctan2(z, rng))
    sort = np.argsort(key)
    key = key[sort]
    xyzr = np.empty((4, len(sort)), dtype=np.float32)
    for row, values in enumerate((x, y, z, rng)):
        np.take(values, sort, out=xyzr[row])
    order = sort if keep is None else keep[sort]
    return RayIndex(xyzr=xyzr, key=key, order=order, n_bins=n_bins)


def _elevation_code(elevation: np.ndarray) -> np.ndarray:
    """int32 code of elevations in [-pi/2, pi/2] (monotone, so a search on codes stays a superset)."""
    code = np.floor((np.asarray(elevation, dtype=np.float64) + math.pi / 2) * ((1 << _ELEV_BITS) / math.pi))
    return np.clip(code, 0, (1 << _ELEV_BITS) - 1).astype(np.int32)


def _boxes(boxes) -> np.ndarray:
    """(M, 7) float64 boxes; an empty input of any shape is (0, 7)."""
    boxes = np.asarray(boxes, dtype=np.float64)
    return check_boxes(boxes.reshape(0, 7) if boxes.size == 0 else boxes)


def _as_index(points) -> RayIndex:
    return points if isinstance(points, RayIndex) else points_by_azimuth(points)


def _box_params(boxes: np.ndarray, cfg: DefenceConfig) -> tuple[np.ndarray, ...]:
    """Per-box slab bounds (12, M) float32, the azimuth wedge (lo, hi) and elevation span (e_lo, e_hi).

    Rows of the bounds: cos, sin, the shrunk footprint's x lo/hi and y lo/hi relative to the origin
    in the box frame, the full footprint's, and z_lo, z_hi.
    """
    cx, cy, cz, l, w, h, yaw = boxes.T
    c, s = np.cos(yaw), np.sin(yaw)
    ox = -(c * cx + s * cy)  # the origin in the box frame
    oy = -(-s * cx + c * cy)
    a_full, b_full = l / 2, w / 2
    a_in, b_in = np.maximum(a_full - cfg.margin_m, 0.0), np.maximum(b_full - cfg.margin_m, 0.0)
    params = np.stack([c, s,
                       -a_in - ox, a_in - ox, -b_in - oy, b_in - oy,
                       -a_full - ox, a_full - ox, -b_full - oy, b_full - oy,
                       cz - h / 2 + cfg.z_margin_m,
                       np.minimum(cz + h / 2 - cfg.z_margin_m, cz - h / 2 + cfg.solid_fraction * h)]).astype(np.float32)
    # Least xy distance from the origin to the full footprint; a return nearer than it less the
    # reach tolerance can neither reach nor pass through the box.
    dist = np.hypot(np.maximum(np.abs(ox) - a_full, 0.0), np.maximum(np.abs(oy) - b_full, 0.0))
    far = np.hypot(np.abs(ox) + a_full, np.abs(oy) + b_full)  # the farthest footprint point
    # A ray's height p_z / L * t must lie in [z_lo, z_hi] at some t in [dist, far]: z / t is monotone
    # in z and in t, so the slopes p_z / L that allow it span the four corners' values.
    z_lo, z_hi = params[10].astype(np.float64), params[11].astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        slopes = np.stack([z_lo / dist, z_lo / far, z_hi / dist, z_hi / far])
    e_lo = np.arctan(slopes.min(axis=0)) - _ANGLE_PAD
    e_hi = np.arctan(slopes.max(axis=0)) + _ANGLE_PAD
    e_lo = np.where(np.isnan(e_lo) | (dist < 1e-6), -math.pi / 2, e_lo)
    e_hi = np.where(np.isnan(e_hi) | (dist < 1e-6), math.pi / 2, e_hi)
    # The footprint's angular wedge, measured from the centre's azimuth (less than pi wide when the
    # origin lies outside the footprint).
    centre_az = np.arctan2(cy, cx)
    corners_x = np.array([1, -1, -1, 1])[None] * a_full[:, None]
    corners_y = np.array([1, 1, -1, -1])[None] * b_full[:, None]
    gx = cx[:, None] + corners_x * c[:, None] - corners_y * s[:, None]
    gy = cy[:, None] + corners_x * s[:, None] + corners_y * c[:, None]
    rel = (np.arctan2(gy, gx) - centre_az[:, None] + math.pi) % (2 * math.pi) - math.pi
    lo = centre_az + rel.min(axis=1) - _ANGLE_PAD
    hi = centre_az + rel.max(axis=1) + _ANGLE_PAD
    around = (dist < 1e-6) | (hi - lo >= math.pi - 1e-6)  # origin in (or on) the footprint: every bin
    lo = np.where(around, -math.pi, lo)
    hi = np.where(around, math.pi, hi)
    return params, lo, hi, e_lo, e_hi


def _candidate_pairs(index: RayIndex, lo: np.ndarray, hi: np.ndarray, e_lo: np.ndarray, e_hi: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(K,) return indices and (K,) box indices of the returns in each box's wedge and elevation span."""
    n = index.n_bins
    b_lo = _azimuth_bin(lo, n)
    b_hi = _azimuth_bin(hi, n)
    nb = np.minimum(b_hi - b_lo + 1, n)  # bins per box, wrapping past +-pi
    pair_box = np.repeat(np.arange(len(lo)), nb)
    first = np.cumsum(nb) - nb
    pair_bin = (np.repeat(b_lo - first, nb) + np.arange(len(pair_box))) % n
    key_bin = pair_bin << _ELEV_BITS
    start = np.searchsorted(index.key, (key_bin | _elevation_code(e_lo)[pair_box]).astype(np.int32), "left")
    stop = np.searchsorted(index.key, (key_bin | _elevation_code(e_hi)[pair_box]).astype(np.int32), "right")
    count = np.maximum(stop - start, 0)
    total = int(count.sum())
    offsets = np.cumsum(count) - count
    ray = np.arange(total, dtype=np.int64) + np.repeat(start - offsets, count)
    return ray, np.repeat(pair_box, count)


def _pair_tests(rays: np.ndarray, params, margin: float, traverse: bool
                ) -> tuple[np.ndarray, np.ndarray]:
    """(K,) through and reach flags of the (return, box) pairs; rays (4, K) x, y, z, L, params 12 rows (K,)."""
    px, py, pz, L = rays
    one, margin = np.float32(1.0), np.float32(margin)
    c, s, sx0, sx1, sy0, sy1, fx0, fx1, fy0, fy1, z_lo, z_hi = params
    # The ray's xy vector in the box frame; the parameter u in [0, 1] runs from the origin to p.
    dx = c * px + s * py
    dy = c * py - s * px
    with np.errstate(divide="ignore", invalid="ignore"):
        ix = one / dx
        iy = one / dy

        def crossing(x0, x1, y0, y1):
            ax, bx = x0 * ix, x1 * ix
            ay, by = y0 * iy, y1 * iy
            u_in = np.maximum(np.minimum(ax, bx), np.minimum(ay, by))
            u_out = np.minimum(np.maximum(ax, bx), np.maximum(ay, by))
            return np.maximum(u_in, np.float32(0.0)), u_out  # the ray starts at the origin

        if traverse:
            u_in, u_out = crossing(sx0, sx1, sy0, sy1)
            z_in, z_out = pz * u_in, pz * u_out
            through = ((u_in < u_out) & (L * (one - u_out) > margin)
                       & (z_in >= z_lo) & (z_in <= z_hi) & (z_out >= z_lo) & (z_out <= z_hi))
            f_in, f_out = crossing(fx0, fx1, fy0, fy1)
            z_hit = pz * f_in
            hits = (f_in < f_out) & (L * (one - f_in) >= -margin) & (z_hit >= z_lo) & (z_hit <= z_hi)
        else:
            # The band as a third slab: z(u) = pz * u lies in [z_lo, z_hi] for u in [band_in, band_out].
            iz = one / pz
            az, bz = z_lo * iz, z_hi * iz
            band_in, band_out = np.minimum(az, bz), np.maximum(az, bz)
            u_in, u_out = crossing(sx0, sx1, sy0, sy1)
            u_in = np.maximum(u_in, band_in)
            through = (u_in < np.minimum(u_out, band_out)) & (L * (one - u_in) > margin)
            f_in, f_out = crossing(fx0, fx1, fy0, fy1)
            f_in = np.maximum(f_in, band_in)
            hits = (f_in < np.minimum(f_out, band_out)) & (L * (one - f_in) >= -margin)
    return through, through | hits


def rays_through_boxes(points, boxes: np.ndarray, cfg: DefenceConfig) -> tuple[np.ndarray, np.ndarray]:
    """(M,) rays that pass through each box, (M,) rays that reach each box (pass through or end inside/at it).

    ``points`` is the receiver's (P, >=3) point cloud in its sensor frame or a :class:`RayIndex` of it.
    """
    boxes = _boxes(boxes)
    M = len(boxes)
    index = _as_index(points)
    finite = np.isfinite(boxes).all(axis=1)
    if not finite.all():  # a box with a NaN or infinite field is not checked: no ray passes or reaches it
        through, reach = np.zeros(M, dtype=np.int64), np.zeros(M, dtype=np.int64)
        through[finite], reach[finite] = rays_through_boxes(index, boxes[finite], cfg)
        return through, reach
    if M == 0 or len(index) == 0:
        return np.zeros(M, dtype=np.int64), np.zeros(M, dtype=np.int64)
    params, lo, hi, e_lo, e_hi = _box_params(boxes, cfg)
    ray, box = _candidate_pairs(index, lo, hi, e_lo, e_hi)
    if len(ray) == 0:
        return np.zeros(M, dtype=np.int64), np.zeros(M, dtype=np.int64)
    # Pairs come grouped by box in box order, so each box's values are repeated rather than gathered.
    per_box = np.bincount(box, minlength=M)
    pair_params = [np.repeat(row, per_box) for row in params]
    through, reach = _pair_tests(np.take(index.xyzr, ray, axis=1), pair_params, cfg.margin_m,
                                 cfg.rule == "traverse")
    return (np.bincount(box[through], minlength=M).astype(np.int64),
            np.bincount(box[reach], minlength=M).astype(np.int64))


def free_space_refuted(points, boxes: np.ndarray, cfg: DefenceConfig) -> np.ndarray:
    """(M,) bool: >= ``min_rays`` rays pass through the box and they are >= ``min_fraction`` of those reaching it."""
    through, reach = rays_through_boxes(points, boxes, cfg)
    share = np.divide(through, reach, out=np.zeros(len(through)), where=reach > 0)
    return (through >= cfg.min_rays) & (share >= cfg.min_fraction)


def filter_detections(detections: Detections, points, cfg: DefenceConfig) -> tuple[Detections, np.ndarray]:
    """Drop refuted boxes (score >= min_score); return the kept detections and the (N,) removed mask.

    With ``cfg.enabled`` False nothing is removed.  ``points`` may be a :class:`RayIndex` so that one
    sort serves every sender of a frame.
    """
    removed = np.zeros(len(detections), dtype=bool)
    if not cfg.enabled or len(detections) == 0:
        return Detections(detections.boxes.copy(), detections.scores.copy()), removed
    checked = np.flatnonzero(detections.scores >= cfg.min_score)
    if len(checked):
        removed[checked] = free_space_refuted(points, detections.boxes[checked], cfg)
    kept = ~removed
    return Detections(detections.boxes[kept], detections.scores[kept]), removed


FLAG_SCORE = 0.5  # refuted boxes at least this confident count against a sender (the paper's confidence)


def flag_refuted(detections: Detections, removed: np.ndarray, coverage: list[np.ndarray], grid: BEVGrid,
                 cfg: DefenceConfig) -> list[bool]:
    """:func:`flag_senders` on the confident boxes ``filter_detections`` removed: low-score clutter in
    free space is routine and judges nobody."""
    return flag_senders(detections.boxes[removed & (detections.scores >= FLAG_SCORE)], coverage, grid, cfg)


def flag_senders(removed_boxes: np.ndarray, coverage: list[np.ndarray], grid: BEVGrid,
                 cfg: DefenceConfig) -> list[bool]:
    """Which senders hold >= max_conflicts refuted boxes inside their coverage.

    ``removed_boxes`` (R, 7) are the refuted boxes (receiver frame); ``coverage[k]`` is sender k's
    bool (H, W) mask over ``grid``'s feature-map cells (:func:`coff.fusion.warp.coverage_masks`).  A
    refuted box counts for every sender whose mask holds the cell of its centre; a centre outside the
    grid counts for none.  With ``cfg.enabled`` False no sender is flagged.
    """
    removed_boxes = _boxes(removed_boxes)
    H, W = grid.map_shape
    masks = [np.asarray(m, dtype=bool) for m in coverage]
    for k, mask in enumerate(masks):
        if mask.shape != (H, W):
            raise ValueError(f"coverage[{k}] is {mask.shape} but the grid's map is {(H, W)}")
    if not cfg.enabled or not masks:
        return [False] * len(masks)
    inside = removed_boxes[grid.contains(removed_boxes[:, :2])]
    col = np.clip(np.floor((inside[:, 0] - grid.x_range[0]) / grid.map_cell).astype(np.int64), 0, W - 1)
    row = np.clip(np.floor((inside[:, 1] - grid.y_range[0]) / grid.map_cell).astype(np.int64), 0, H - 1)
    return [bool(int(mask[row, col].sum()) >= cfg.max_conflicts) for mask in masks]


# ----------------------------------------------------------------------------------- agreement gate

AGREE_SCORE = 0.5  # boxes this confident take part in the comparison
AGREE_PAIR_M = 2.0  # a receiver box and a sender box closer than this are the same car (parked cars stand ~2.5 m apart)
AGREE_MIN_PAIRS = 3  # fewer shared cars: no evidence either way, the sender is kept
AGREE_MAX_OFFSET_M = 0.6  # median distance of the shared cars above which the sender is misaligned


@dataclass(frozen=True)
class PoseFit:
    """When the agreement gate refits a sender's claimed pose on the shared cars (``sender_agreement``)."""

    # the claimed offset above which a fit is tried. On honest senders (no pose error) a fit only ever
    # moves them (0.6-0.7 m, bench/pose_correction.py), and trying it from a smaller offset corrects no
    # more of the error of the fused senders, so only senders the gate would otherwise drop are refitted
    min_offset_m: float = AGREE_MAX_OFFSET_M
    max_residual_m: float = 0.3  # the fit is kept when the shared cars then agree to this (detection noise)
    max_residual_share: float = math.inf  # ... and to this share of the claimed offset (the first rule tried: 0.7)
    rounds: int = 3  # pair, fit, pair again (ICP): a 1 m error pairs only some of the cars at first
    rotate_spread_m: float = 5.0  # shared cars closer together than this (RMS about their centre) fix no rotation
    rotate_pairs: int = 4  # and fewer pairs than this fix a shift only (three pairs fit almost any rigid motion)


@dataclass(frozen=True)
class Agreement:
    """How a sender's own confident boxes, by the pose it claims, sit on the receiver's (agreement gate).

    ``correction`` (4x4, receiver frame; None: the claimed pose stands) goes left of the claimed
    sender -> receiver transform; ``residual_m`` is the shared cars' median offset after it.
    """

    shared: int  # cars both see: receiver boxes with a sender box within AGREE_PAIR_M
    offset_m: float  # their median offset by the claimed pose (0 without evidence)
    correction: np.ndarray | None = None
    residual_m: float | None = None

    @property
    def disagrees(self) -> bool:
        """Misaligned even after any correction: a replayed map, or a pose error the cars cannot fix."""
        left = self.offset_m if self.correction is None else self.residual_m
        return self.shared >= AGREE_MIN_PAIRS and left > AGREE_MAX_OFFSET_M


def sender_agreement(receiver_boxes: np.ndarray, receiver_scores: np.ndarray, sender_boxes: np.ndarray,
                     sender_scores: np.ndarray, correct: bool = True, fit: PoseFit = PoseFit()) -> Agreement:
    """Compare a sender's own boxes (in the receiver frame, by its claimed pose) with the receiver's.

    A wrong pose (localisation error) shifts all the cars both see alike, so with ``correct`` a sender
    the gate would drop is refitted on them (rigid, ground plane; the rotation only from enough cars
    spread far enough to fix one) and kept if they then agree (``PoseFit``).  A stale or replayed map
    moves the cars each its own way, which no rigid fit explains: its residual stays and the gate
    drops it.  Honest senders agree to detection noise (~0.2 m) and are left as claimed.  Without
    ``AGREE_MIN_PAIRS`` shared cars there is no evidence and the sender is kept as it is.
    """
    rx = np.asarray(receiver_boxes)[np.asarray(receiver_scores) >= AGREE_SCORE][:, :2].astype(np.float64)
    tx = np.asarray(sender_boxes)[np.asarray(sender_scores) >= AGREE_SCORE][:, :2].astype(np.float64)
    if len(rx) == 0 or len(tx) == 0:
        return Agreement(0, 0.0)
    ri, ti, dist = _shared_cars(rx, tx)
    if len(dist) < AGREE_MIN_PAIRS:
        return Agreement(len(dist), 0.0)
    claimed = Agreement(len(dist), float(np.median(dist)))
    if not correct or claimed.offset_m <= fit.min_offset_m:
        return claimed
    T = np.identity(4)
    for _ in range(fit.rounds):
        T = _fit_shared(tx[ti] @ T[:2, :2].T + T[:2, 3], rx[ri], fit) @ T
        ri, ti, moved = _shared_cars(rx, tx @ T[:2, :2].T + T[:2, 3])
        if len(moved) < AGREE_MIN_PAIRS:
            return claimed
    residual = float(np.median(moved))
    if residual > min(fit.max_residual_m, fit.max_residual_share * claimed.offset_m):
        return claimed
    return Agreement(len(moved), claimed.offset_m, T, residual)


def _shared_cars(rx: np.ndarray, tx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each receiver centre's nearest sender centre, where closer than AGREE_PAIR_M: (rows, cols, m)."""
    d = np.hypot(rx[:, None, 0] - tx[None, :, 0], rx[:, None, 1] - tx[None, :, 1])
    nearest = np.argmin(d, axis=1)
    dist = d[np.arange(len(rx)), nearest]
    keep = dist < AGREE_PAIR_M
    return np.flatnonzero(keep), nearest[keep], dist[keep]


def _fit_shared(src: np.ndarray, dst: np.ndarray, fit: PoseFit) -> np.ndarray:
    """The rigid ground-plane fit of the pairs; a shift alone when they are too few or too close together."""
    spread = np.sqrt(np.mean(np.sum((src - src.mean(axis=0)) ** 2, axis=1)))
    if len(src) >= fit.rotate_pairs and spread >= fit.rotate_spread_m:
        return fit_rigid_2d(src, dst)
    T = np.identity(4)
    T[:2, 3] = np.median(dst - src, axis=0)
    return T


# ----------------------------------------------------------------------------------- map check

MAX_DENSE_SHARE = 0.8  # a sender map non-zero in more of its covered cells is no LiDAR scan


def dense_share(sender_map: torch.Tensor, mask: torch.Tensor) -> float:
    """Share of the sender's covered cells where its map is not zero.

    The encoder writes zeros wherever a pillar got no point, so an honest LiDAR map is sparse: 8-32 %
    of the covered cells on the simulated VLP-16 scenes.  A map changed everywhere (a dense
    adversarial perturbation) is not.
    """
    covered = mask.bool()
    if not bool(covered.any()):
        return 0.0
    occupied = occupied_columns(sender_map.detach().reshape(len(sender_map), -1)).view(covered.shape)
    return float((occupied & covered).sum()) / float(covered.sum())
