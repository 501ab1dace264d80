"""Poses and rigid transforms against independently written matrices."""
import math

import numpy as np
import pytest

from coff.geometry.transforms import (
    as_pose_matrix, invert, matrix_to_pose, pose_to_matrix, sender_to_receiver, transform_points, yaw_of,
)


def rot_x(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def expected_x_to_world(x, y, z, roll, yaw, pitch):
    """OpenCOOD's x_to_world written as elementary rotations: CARLA's left-handed pitch/roll
    become negative right-handed angles, applied roll first, then pitch, then yaw."""
    m = np.identity(4)
    m[:3, :3] = rot_z(yaw) @ rot_y(-pitch) @ rot_x(-roll)
    m[:3, 3] = (x, y, z)
    return m


@pytest.mark.parametrize("pose", [
    (0, 0, 0, 0, 0, 0), (10, -3, 1.9, 0, 90, 0), (1, 2, 3, 5, -30, 0), (1, 2, 3, 0, 45, 12),
    (-50.5, 120.25, 0.3, -7.5, 173, 3.25), (4, 5, 6, 20, -100, -15),
])
def test_pose_to_matrix_matches_elementary_rotations(pose):
    np.testing.assert_allclose(pose_to_matrix(pose), expected_x_to_world(*pose), atol=1e-12)


def test_pose_to_matrix_hand_case():
    # yaw 90 deg: the sensor's forward axis points along world +y
    m = pose_to_matrix([10, 20, 1.5, 0, 90, 0])
    np.testing.assert_allclose(m @ [1, 0, 0, 1], [10, 21, 1.5, 1], atol=1e-12)
    np.testing.assert_allclose(m @ [0, 1, 0, 1], [9, 20, 1.5, 1], atol=1e-12)


def test_matrix_to_pose_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(200):
        pose = np.concatenate([rng.uniform(-100, 100, 3), rng.uniform(-30, 30, 1), rng.uniform(-179, 179, 1),
                               rng.uniform(-30, 30, 1)])
        np.testing.assert_allclose(matrix_to_pose(pose_to_matrix(pose)), pose, atol=1e-9)


def test_as_pose_matrix_shapes():
    pose = [1, 2, 3, 4, 50, 6]
    np.testing.assert_allclose(as_pose_matrix(pose), pose_to_matrix(pose))
    m = pose_to_matrix(pose)
    np.testing.assert_allclose(as_pose_matrix(m.tolist()), m)
    np.testing.assert_allclose(as_pose_matrix(m.ravel()), m)
    assert as_pose_matrix(m) is not m  # a copy: callers may mutate it
    with pytest.raises(ValueError):
        as_pose_matrix([1, 2, 3])
    with pytest.raises(ValueError):
        as_pose_matrix(np.zeros((3, 4)))
    bad = m.copy()
    bad[3] = [0, 0, 1, 1]
    with pytest.raises(ValueError):
        as_pose_matrix(bad)


def test_invert():
    m = pose_to_matrix([3, -4, 1, 10, 70, -5])
    np.testing.assert_allclose(invert(m) @ m, np.identity(4), atol=1e-12)
    np.testing.assert_allclose(invert(m), np.linalg.inv(m), atol=1e-12)


def test_sender_to_receiver_hand_cases():
    receiver = pose_to_matrix([100, 50, 1.8, 0, 0, 0])
    sender = pose_to_matrix([110, 50, 1.8, 0, 0, 0])  # 10 m ahead, same heading
    T = sender_to_receiver(sender, receiver)
    np.testing.assert_allclose(T @ [0, 0, 0, 1], [10, 0, 0, 1], atol=1e-12)
    # receiver facing +y (yaw 90): a sender 10 m along world +y is 10 m ahead, facing left of it
    receiver = pose_to_matrix([0, 0, 0, 0, 90, 0])
    sender = pose_to_matrix([0, 10, 0, 0, 180, 0])
    T = sender_to_receiver(sender, receiver)
    np.testing.assert_allclose(T @ [0, 0, 0, 1], [10, 0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(T @ [1, 0, 0, 1], [10, 1, 0, 1], atol=1e-12)
    assert yaw_of(T) == pytest.approx(math.pi / 2)


def test_transform_points_keeps_intensity_and_dtype():
    pts = np.array([[1, 0, 0, 0.5], [0, 2, 1, 0.25]], dtype=np.float32)
    out = transform_points(pts, pose_to_matrix([1, 1, 0, 0, 90, 0]))
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, [[1, 2, 0, 0.5], [-1, 1, 1, 0.25]], atol=1e-6)


def _brute_force_rigid_fit(src, dst):
    """Oracle: the angle by a fine search (then golden-section), the translation in closed form for it."""
    def cost(theta):
        R = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
        t = dst.mean(axis=0) - R @ src.mean(axis=0)
        return float(np.sum((src @ R.T + t - dst) ** 2)), R, t

    grid = np.linspace(-np.pi, np.pi, 20001)
    lo = grid[int(np.argmin([cost(a)[0] for a in grid]))] - 4e-4
    hi = lo + 8e-4
    for _ in range(60):
        a, b = lo + (hi - lo) * 0.382, lo + (hi - lo) * 0.618
        lo, hi = (lo, b) if cost(a)[0] < cost(b)[0] else (a, hi)
    return cost(0.5 * (lo + hi))


def test_fit_rigid_2d_recovers_a_known_motion_and_matches_the_brute_force_oracle():
    from coff.geometry.transforms import fit_rigid_2d

    rng = np.random.default_rng(4)
    src = rng.uniform(-30, 60, size=(7, 2))
    theta, t = np.radians(-37.0), np.array([4.0, -2.5])
    R = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    T = fit_rigid_2d(src, src @ R.T + t)
    np.testing.assert_allclose(T[:2, :2], R, atol=1e-12)
    np.testing.assert_allclose(T[:2, 3], t, atol=1e-10)
    np.testing.assert_allclose(T[2:, :], np.identity(4)[2:, :])  # z and the last row untouched
    noisy = src @ R.T + t + rng.normal(0, 0.5, size=src.shape)
    T = fit_rigid_2d(src, noisy)
    best, R_o, t_o = _brute_force_rigid_fit(src, noisy)
    assert np.sum((src @ T[:2, :2].T + T[:2, 3] - noisy) ** 2) == pytest.approx(best, rel=1e-9)
    np.testing.assert_allclose(T[:2, :2], R_o, atol=1e-6)
    np.testing.assert_allclose(T[:2, 3], t_o, atol=1e-4)
    with pytest.raises(ValueError, match="N >= 2"):
        fit_rigid_2d(src[:1], noisy[:1])
    with pytest.raises(ValueError, match="N >= 2"):
        fit_rigid_2d(src, noisy[:3])
