"""coff.geometry.camera against hand-computed pinhole projections and shapely rect overlaps."""
import numpy as np
import pytest
from shapely.geometry import box as shapely_rect

from coff.geometry.camera import (
    NEAR_DEPTH, CameraView, box_image_rects, boxes_in_fov, clip_to_image, dontcare_ignored, project_to_image,
    rect_overlap_fraction,
)
from coff.geometry.boxes import box_corners

# A synthetic KITTI-like camera: cam x = -LiDAR y, cam y = -LiDAR z, cam z = LiDAR x, focal 500 px,
# principal point (320, 120), image 640 x 240.
F, CX, CY, W, H = 500.0, 320.0, 120.0, 640, 240
K = np.array([[F, 0, CX], [0, F, CY], [0, 0, 1]])
VELO_TO_CAM = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], dtype=np.float64)
PROJECTION = K @ np.column_stack([VELO_TO_CAM, np.zeros(3)])


def camera(dontcare=()):
    return CameraView(PROJECTION, (W, H), np.array(dontcare, dtype=np.float64).reshape(-1, 4))


def car(x, y=0.0, z=0.0, l=4.0, w=2.0, h=1.5, yaw=0.0):
    return [x, y, z, l, w, h, yaw]


def pinhole(point, shift=(0.0, 0.0, 0.0)):
    """Hand pinhole: camera coordinates written out, then u = f X / Z + cx, v = f Y / Z + cy."""
    x, y, z = point
    cam_x, cam_y, cam_z = -y + shift[0], -z + shift[1], x + shift[2]
    return F * cam_x / cam_z + CX, F * cam_y / cam_z + CY, cam_z


def test_project_to_image_matches_hand_pinhole():
    # (10, 2, 1) -> camera (-2, -1, 10) -> u = 500 * -0.2 + 320 = 220, v = 500 * -0.1 + 120 = 70
    pixels, depth = project_to_image(np.array([[10.0, 2.0, 1.0]]), PROJECTION)
    np.testing.assert_allclose(pixels, [[220.0, 70.0]])
    np.testing.assert_allclose(depth, [10.0])
    # a projection with a translation (as KITTI's P2 @ R0 @ Tr has), random points
    shift = np.array([0.06, -0.08, -0.27])
    shifted = K @ np.column_stack([VELO_TO_CAM, shift])
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(1, 60, 50), rng.uniform(-20, 20, 50), rng.uniform(-3, 2, 50)])
    pixels, depth = project_to_image(points, shifted)
    expected = np.array([pinhole(p, shift) for p in points])
    np.testing.assert_allclose(pixels, expected[:, :2], rtol=1e-12)
    np.testing.assert_allclose(depth, expected[:, 2], rtol=1e-12)


def test_points_behind_the_camera_have_no_pixel():
    pixels, depth = project_to_image(np.array([[-5.0, 1.0, 0.0], [0.0, 1.0, 0.0], [5.0, 1.0, 0.0]]), PROJECTION)
    np.testing.assert_allclose(depth, [-5.0, 0.0, 5.0])
    assert np.isnan(pixels[:2]).all() and np.isfinite(pixels[2]).all()
    assert project_to_image(np.zeros((0, 3)), PROJECTION)[0].shape == (0, 2)
    with pytest.raises(ValueError):
        project_to_image(np.zeros((2, 3)), np.zeros((3, 3)))


def test_box_rect_in_front_hand_computed():
    # corners x in {8, 12}, y in {-1, 1}, z in {-0.75, 0.75}: the extremes are on the near face x = 8
    rect = box_image_rects(np.array([car(10.0)]), PROJECTION)[0]
    np.testing.assert_allclose(rect, [CX - F / 8, CY - F * 0.75 / 8, CX + F / 8, CY + F * 0.75 / 8])


def test_box_rect_equals_dense_edge_sampling():
    """Oracle: points sampled densely along the 12 edges, those in front of the near plane projected
    with the hand pinhole; their min / max is the rect (boxes in front, straddling and rotated)."""
    rng = np.random.default_rng(1)
    boxes = np.array([car(rng.uniform(-3, 40), rng.uniform(-15, 15), rng.uniform(-1.5, 1), rng.uniform(3, 6),
                          rng.uniform(1.5, 2.5), rng.uniform(1.3, 2), rng.uniform(-np.pi, np.pi)) for _ in range(30)])
    rects = box_image_rects(boxes, PROJECTION)
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    t = np.linspace(0.0, 1.0, 20001)[:, None]
    for box, rect in zip(boxes, rects):
        corners = box_corners(box[None])[0]
        samples = np.concatenate([corners[a] + t * (corners[b] - corners[a]) for a, b in edges])
        samples = samples[samples[:, 0] >= NEAR_DEPTH]  # depth = LiDAR x for this camera
        if len(samples) == 0:
            assert np.isnan(rect).all()
            continue
        uv = np.array([pinhole(p)[:2] for p in samples])
        expected = [uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()]
        # sampling approaches the near-plane crossing from inside: tolerance relative to the rect size
        np.testing.assert_allclose(rect, expected, rtol=2e-3, atol=1e-6 * np.ptp(expected))


def test_box_straddling_the_camera_is_clipped_not_mirrored():
    # x in {-1, 3}: the back corners are behind the camera; edges cross depth 0.1 at y = +-1, z = +-0.75
    straddle = np.array([car(1.0)])
    rect = box_image_rects(straddle, PROJECTION)[0]
    np.testing.assert_allclose(rect, [CX - F / NEAR_DEPTH, CY - F * 0.75 / NEAR_DEPTH,
                                      CX + F / NEAR_DEPTH, CY + F * 0.75 / NEAR_DEPTH])
    # projecting all 8 corners blindly gives a different (wrong) rect: the corners behind flip over
    homogeneous = np.c_[box_corners(straddle)[0], np.ones(8)] @ PROJECTION.T
    naive = homogeneous[:, :2] / homogeneous[:, 2:]
    assert not np.allclose([naive[:, 0].min(), naive[:, 0].max()], rect[[0, 2]])
    # no corner in front of the near plane: NaN
    assert np.isnan(box_image_rects(np.array([car(-10.0)]), PROJECTION)).all()
    assert box_image_rects(np.zeros((0, 7)), PROJECTION).shape == (0, 4)


def test_boxes_in_fov_known_answers():
    u_centre_at_left_edge = (CX / F) * 10.0  # y at which the centre projects to u = 0 at x = 10
    cases = {
        "ahead": (car(10.0), True),
        "behind the camera": (car(-10.0), False),
        "beside the camera, centre behind": (car(-0.5, 1.0), False),  # rect overlaps, centre depth < 0
        "straddling the camera, centre in front": (car(1.0), True),
        "left of the image": (car(10.0, 20.0), False),  # u in [-1070, -472]
        "right of the image": (car(10.0, -20.0), False),
        "straddling the left edge": (car(10.0, u_centre_at_left_edge), True),
        "above the image": (car(10.0, 0.0, 8.0), False),  # v of the bottom face: 120 - 500 * 7.25 / 12 < 0
        "far ahead": (car(70.0), True),
    }
    boxes = np.array([b for b, _ in cases.values()])
    got = boxes_in_fov(boxes, camera())
    assert dict(zip(cases, got.tolist())) == {name: expected for name, (_, expected) in cases.items()}
    assert boxes_in_fov(np.zeros((0, 7)), camera()).shape == (0,)


def test_rect_overlap_fraction_against_shapely():
    rng = np.random.default_rng(2)
    def rects(n):
        xy = rng.uniform(0, 100, (n, 2))
        return np.column_stack([xy, xy + rng.uniform(1, 60, (n, 2))])
    a, b = rects(40), rects(15)
    a[0] = [10, 10, 10, 30]  # zero area: 0
    got = rect_overlap_fraction(a, b)
    for i, ra in enumerate(a):
        pa = shapely_rect(*ra)
        for k, rb in enumerate(b):
            expected = pa.intersection(shapely_rect(*rb)).area / pa.area if pa.area > 0 else 0.0
            assert got[i, k] == pytest.approx(expected, abs=1e-12)


def test_dontcare_ignored_against_shapely():
    rng = np.random.default_rng(3)
    boxes = np.array([car(rng.uniform(4, 50), rng.uniform(-20, 20), rng.uniform(-1.5, 0.5), yaw=rng.uniform(-3, 3))
                      for _ in range(60)] + [car(1.0), car(-10.0), car(10.0, 20.0)])
    xy = rng.uniform([0, 0], [W, H], (6, 2))
    dontcare = np.column_stack([xy, xy + rng.uniform(20, 250, (6, 2))])
    cam = camera(dontcare)
    image = shapely_rect(0, 0, W, H)
    rects = box_image_rects(boxes, PROJECTION)
    for min_overlap in (0.0, 0.3, 0.7):
        got = dontcare_ignored(boxes, cam, min_overlap)
        for rect, flag in zip(rects, got):
            if np.isnan(rect).any():
                assert not flag
                continue
            clipped = shapely_rect(*rect).intersection(image)
            fractions = [clipped.intersection(shapely_rect(*d)).area / clipped.area if clipped.area > 0 else 0.0
                         for d in dontcare]
            assert flag == any(f > min_overlap for f in fractions)
    assert 0 < dontcare_ignored(boxes, cam, 0.3).sum() < len(boxes)


def test_dontcare_ignored_known_answers():
    rect = box_image_rects(np.array([car(10.0)]), PROJECTION)[0]  # 257.5, 73.125, 382.5, 166.875
    x1, y1, x2, y2 = rect
    half = [x1, y1, (x1 + x2) / 2, y2]  # covers exactly half of the box's rect
    assert dontcare_ignored(np.array([car(10.0)]), camera([half]), 0.49).tolist() == [True]
    assert dontcare_ignored(np.array([car(10.0)]), camera([half]), 0.5).tolist() == [False]  # strictly more
    # the rect is clipped to the image first: a box half off the left edge, DontCare on its visible part
    edge = np.array([car(10.0, (CX / F) * 10.0)])
    edge_rect = box_image_rects(edge, PROJECTION)[0]
    np.testing.assert_allclose(edge_rect[[0, 2]], [CX - F * 7.4 / 8, CX - F * 5.4 / 12])  # u in [-142.5, 95]
    visible = [0.0, 0.0, edge_rect[2], H]  # all of the visible part, 95 / 237.5 = 40 % of the unclipped rect
    assert dontcare_ignored(edge, camera([visible]), 0.9).tolist() == [True]
    # no DontCare, or boxes outside the image / behind the camera: never ignored
    assert dontcare_ignored(np.array([car(10.0)]), camera(), 0.0).tolist() == [False]
    everywhere = [[-1e6, -1e6, 1e6, 1e6]]
    assert dontcare_ignored(np.array([car(-10.0), car(10.0, 20.0)]), camera(everywhere), 0.0).tolist() == [False, False]
    assert dontcare_ignored(np.zeros((0, 7)), camera(everywhere), 0.5).shape == (0,)


def test_clip_to_image():
    np.testing.assert_allclose(clip_to_image(np.array([[-5, 10, 700, 300]]), (W, H)), [[0, 10, W, H]])


def test_camera_view_validation():
    cam = CameraView(PROJECTION.tolist(), (640.0, 240), [])
    assert cam.image_size == (640, 240) and cam.dontcare.shape == (0, 4) and cam.projection.dtype == np.float64
    with pytest.raises(ValueError, match="3x4"):
        CameraView(np.zeros((4, 4)), (W, H), np.zeros((0, 4)))
    with pytest.raises(ValueError, match="image_size"):
        CameraView(PROJECTION, (0, H), np.zeros((0, 4)))
    with pytest.raises(ValueError, match="image_size"):
        CameraView(PROJECTION, (W,), np.zeros((0, 4)))
    with pytest.raises(ValueError, match="dontcare"):
        CameraView(PROJECTION, (W, H), np.zeros((2, 3)))
