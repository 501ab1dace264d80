"""Rotated BEV / 3D IoU against shapely and hand-checked cases, numpy and torch."""
import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from coff.geometry.boxes import bev_corners
from coff.geometry.iou import (
    bev_corners_torch, bev_intersection_area, bev_iou, bev_iou_paired, bev_iou_paired_torch, bev_iou_torch, iou_3d,
    iou_3d_paired, iou_3d_paired_torch, iou_3d_torch,
)

N_PAIRS = 3000


def _random_boxes(rng, n, spread=3.0):
    return np.column_stack([
        rng.uniform(-spread, spread, n), rng.uniform(-spread, spread, n) + 40.0, rng.uniform(-1, 1, n),
        rng.uniform(0.5, 5.0, n), rng.uniform(0.5, 3.0, n), rng.uniform(0.5, 2.0, n),
        rng.uniform(-math.pi, math.pi, n)])


def _degenerate_boxes(rng, n):
    """Integer centres/sizes and right-angle yaws: shared edges, shared corners, containment."""
    return np.column_stack([
        rng.integers(-2, 3, n), rng.integers(-2, 3, n), rng.integers(-1, 2, n) * 0.5,
        rng.integers(1, 5, n), rng.integers(1, 5, n), rng.integers(1, 3, n),
        rng.integers(-2, 2, n) * (math.pi / 2)]).astype(np.float64)


def _shapely_iou(a, b):
    """Oracle: (bev IoU, 3D IoU) of paired rows via shapely polygons."""
    ca, cb = bev_corners(a), bev_corners(b)
    bev, full = [], []
    for i in range(len(a)):
        pa, pb = Polygon(ca[i]), Polygon(cb[i])
        inter = pa.intersection(pb).area
        bev.append(inter / (pa.area + pb.area - inter))
        dz = max(0.0, min(a[i, 2] + a[i, 5] / 2, b[i, 2] + b[i, 5] / 2) - max(a[i, 2] - a[i, 5] / 2, b[i, 2] - b[i, 5] / 2))
        inter3 = inter * dz
        full.append(inter3 / (pa.area * a[i, 5] + pb.area * b[i, 5] - inter3))
    return np.array(bev), np.array(full)


def _paired(fn, a, b, chunk=40):
    """Diagonal of fn over blocks: one pair per row, but through the (N, M) code path."""
    return np.concatenate([np.diag(np.asarray(fn(a[s:s + chunk], b[s:s + chunk]))) for s in range(0, len(a), chunk)])


@pytest.fixture(scope="module")
def oracle_pairs():
    rng = np.random.default_rng(7)
    a = np.concatenate([_random_boxes(rng, N_PAIRS - 600), _degenerate_boxes(rng, 600)])
    b = np.concatenate([_random_boxes(rng, N_PAIRS - 600), _degenerate_boxes(rng, 600)])
    return a, b, *_shapely_iou(a, b)


N_MATRIX = 600  # pairs also checked through the (N, M) path: the diagonal of 40 x 40 blocks


def test_numpy_matches_shapely(oracle_pairs):
    a, b, ref_bev, ref_3d = oracle_pairs
    assert (ref_bev > 0).mean() > 0.3  # the oracle set really exercises overlaps
    np.testing.assert_allclose(bev_iou_paired(a, b), ref_bev, atol=1e-6, rtol=0)
    np.testing.assert_allclose(iou_3d_paired(a, b), ref_3d, atol=1e-6, rtol=0)
    tail = slice(N_PAIRS - N_MATRIX, None)  # random and degenerate boxes both
    np.testing.assert_allclose(_paired(bev_iou, a[tail], b[tail]), ref_bev[tail], atol=1e-6, rtol=0)
    np.testing.assert_allclose(_paired(iou_3d, a[tail], b[tail]), ref_3d[tail], atol=1e-6, rtol=0)


def test_torch_float64_matches_shapely(oracle_pairs):
    a, b, ref_bev, ref_3d = oracle_pairs
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    np.testing.assert_allclose(bev_iou_paired_torch(ta, tb).numpy(), ref_bev, atol=1e-6, rtol=0)
    np.testing.assert_allclose(iou_3d_paired_torch(ta, tb).numpy(), ref_3d, atol=1e-6, rtol=0)
    tail = slice(N_PAIRS - N_MATRIX, None)
    np.testing.assert_allclose(_paired(lambda x, y: bev_iou_torch(x, y).numpy(), ta[tail], tb[tail]),
                               ref_bev[tail], atol=1e-6, rtol=0)
    np.testing.assert_allclose(_paired(lambda x, y: iou_3d_torch(x, y).numpy(), ta[tail], tb[tail]),
                               ref_3d[tail], atol=1e-6, rtol=0)


def test_near_degenerate_far_from_origin():
    """Right angles nudged by 1e-12..1e-7 rad, 10 km from the origin: near-parallel edges whose
    vertices sit right at the clipping tolerance (this once extrapolated a cut point to 1e7 m)."""
    rng = np.random.default_rng(11)
    a, b = _degenerate_boxes(rng, 1500), _degenerate_boxes(rng, 1500)
    for boxes in (a, b):
        boxes[:, :2] += (1e4, -5e3)
        boxes[:, 0] += rng.choice([0.0, 1e-12, 1e-9], len(boxes))
        boxes[:, 6] += rng.choice([0.0, 1e-12, -1e-9, 1e-9, 1e-7], len(boxes))
    ref_bev, ref_3d = _shapely_iou(a, b)
    np.testing.assert_allclose(bev_iou_paired(a, b), ref_bev, atol=1e-6, rtol=0)
    np.testing.assert_allclose(iou_3d_paired_torch(torch.from_numpy(a), torch.from_numpy(b)).numpy(), ref_3d, atol=1e-6, rtol=0)
    as32 = bev_iou_paired_torch(torch.from_numpy(a).float(), torch.from_numpy(b).float()).numpy()
    assert np.all((as32 >= 0) & (as32 <= 1 + 1e-6))
    np.testing.assert_allclose(as32, ref_bev, atol=1e-3)  # float32 cannot see the nudges at 10 km


def test_full_matrix_matches_pairwise_and_torch_float32():
    rng = np.random.default_rng(3)
    a, b = _random_boxes(rng, 60, spread=6), _random_boxes(rng, 45, spread=6)
    full = bev_iou(a, b)
    assert full.shape == (60, 45)
    ca, cb = bev_corners(a), bev_corners(b)
    for i, j in [(0, 0), (5, 17), (59, 44), (30, 2)]:
        pa, pb = Polygon(ca[i]), Polygon(cb[j])
        inter = pa.intersection(pb).area
        assert full[i, j] == pytest.approx(inter / (pa.area + pb.area - inter), abs=1e-9)
    as32 = bev_iou_torch(torch.from_numpy(a).float(), torch.from_numpy(b).float())
    assert as32.dtype == torch.float32
    np.testing.assert_allclose(as32.numpy(), full, atol=1e-4)


def test_chunking_gives_same_result():
    rng = np.random.default_rng(4)
    a = _random_boxes(rng, 40, spread=2)
    np.testing.assert_array_equal(bev_intersection_area(a, a, chunk_pairs=7), bev_intersection_area(a, a))


BOX = [10.0, -3.0, 0.5, 4.0, 2.0, 1.5, 0.3]


@pytest.mark.parametrize("impl", ["numpy", "torch"])
def test_hand_checked_cases(impl):
    if impl == "numpy":
        bev, full = bev_iou, iou_3d
    else:
        def bev(a, b): return bev_iou_torch(torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64)).numpy()
        def full(a, b): return iou_3d_torch(torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64)).numpy()
    one = lambda f, a, b: float(f(np.array([a]), np.array([b]))[0, 0])  # noqa: E731
    assert one(bev, BOX, BOX) == pytest.approx(1.0, abs=1e-12)
    assert one(full, BOX, BOX) == pytest.approx(1.0, abs=1e-12)
    assert one(bev, BOX, [20.0, 5.0, 0.5, 4.0, 2.0, 1.5, 0.3]) == 0.0
    square = [0.0, 0.0, 0.0, 3.0, 3.0, 1.0, 0.2]
    assert one(bev, square, [0.0, 0.0, 0.0, 3.0, 3.0, 1.0, 0.2 + math.pi / 2]) == pytest.approx(1.0, abs=1e-12)
    # 4x2 turned 90 degrees about its centre: intersection 2x2 = 4, union 8 + 8 - 4 = 12
    assert one(bev, [1.0, 2.0, 0.0, 4.0, 2.0, 1.0, 0.0], [1.0, 2.0, 0.0, 4.0, 2.0, 1.0, math.pi / 2]) == pytest.approx(1 / 3, abs=1e-12)
    # a 1x1 box inside a rotated 4x2 one: IoU is the area ratio 1/8
    assert one(bev, [0.0, 0.0, 0.0, 4.0, 2.0, 1.0, 0.7], [0.1, 0.0, 0.0, 1.0, 1.0, 1.0, -0.2]) == pytest.approx(1 / 8, abs=1e-12)
    # same footprint, half the height overlapping: 3D IoU = 0.5 / 1.5
    assert one(full, [0.0, 0.0, 0.0, 4.0, 2.0, 1.0, 0.0], [0.0, 0.0, 0.5, 4.0, 2.0, 1.0, 0.0]) == pytest.approx(1 / 3, abs=1e-12)
    # boxes sharing one edge touch but do not overlap
    assert one(bev, [0.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0], [2.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0]) == pytest.approx(0.0, abs=1e-12)
    # half-overlapping along x: intersection 1x2, union 6 -> 1/3
    assert one(bev, [0.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0], [1.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0]) == pytest.approx(1 / 3, abs=1e-12)
    # stacked boxes: full BEV overlap, no z overlap
    assert one(full, BOX, [*BOX[:2], BOX[2] + 1.5, *BOX[3:]]) == pytest.approx(0.0, abs=1e-12)
    # a zero-size box has IoU 0, not NaN
    assert one(full, BOX, [*BOX[:3], 0.0, 0.0, 0.0, 0.0]) == 0.0


def test_empty_inputs():
    assert bev_iou(np.zeros((0, 7)), np.array([BOX])).shape == (0, 1)
    assert iou_3d_torch(torch.zeros(3, 7), torch.zeros(0, 7)).shape == (3, 0)
    with pytest.raises(ValueError):
        bev_iou(np.zeros((3, 6)), np.zeros((3, 7)))


def test_torch_corners_match_numpy_corners():
    rng = np.random.default_rng(5)
    boxes = _random_boxes(rng, 20)
    np.testing.assert_allclose(bev_corners_torch(torch.from_numpy(boxes)).numpy(), bev_corners(boxes), atol=1e-12)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    rng = np.random.default_rng(6)
    a, b = _random_boxes(rng, 200), _random_boxes(rng, 150)
    cpu = iou_3d_torch(torch.from_numpy(a), torch.from_numpy(b))
    gpu = iou_3d_torch(torch.from_numpy(a).cuda(), torch.from_numpy(b).cuda())
    assert gpu.is_cuda
    np.testing.assert_allclose(gpu.cpu().numpy(), cpu.numpy(), atol=1e-9)
