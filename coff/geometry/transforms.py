"""Poses and rigid transforms (conventions in :mod:`coff.geometry.conventions`)."""
from __future__ import annotations

from typing import Sequence

import numpy as np


def pose_to_matrix(pose: Sequence[float]) -> np.ndarray:
    """OPV2V ``[x, y, z, roll, yaw, pitch]`` (m, degrees) -> 4x4 sensor->world matrix.

    Identical to OpenCOOD's ``x_to_world`` so that real OPV2V poses mean what they mean there.
    """
    x, y, z, roll, yaw, pitch = (float(v) for v in pose)
    cy, sy = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
    cr, sr = np.cos(np.radians(roll)), np.sin(np.radians(roll))
    cp, sp = np.cos(np.radians(pitch)), np.sin(np.radians(pitch))
    m = np.identity(4)
    m[:3, 3] = (x, y, z)
    m[0, 0] = cp * cy
    m[0, 1] = cy * sp * sr - sy * cr
    m[0, 2] = -cy * sp * cr - sy * sr
    m[1, 0] = sy * cp
    m[1, 1] = sy * sp * sr + cy * cr
    m[1, 2] = -sy * sp * cr + cy * sr
    m[2, 0] = sp
    m[2, 1] = -cp * sr
    m[2, 2] = cp * cr
    return m


def matrix_to_pose(m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pose_to_matrix`: 4x4 -> ``[x, y, z, roll, yaw, pitch]`` in degrees."""
    m = np.asarray(m, dtype=np.float64)
    pitch = np.arcsin(np.clip(m[2, 0], -1.0, 1.0))
    yaw = np.arctan2(m[1, 0], m[0, 0])
    roll = np.arctan2(-m[2, 1], m[2, 2])
    return np.array([m[0, 3], m[1, 3], m[2, 3], *np.degrees([roll, yaw, pitch])])


def as_pose_matrix(pose) -> np.ndarray:
    """Accept an OPV2V 6-vector or a V2V4Real 4x4 matrix (nested list or array); return 4x4."""
    arr = np.asarray(pose, dtype=np.float64)
    if arr.shape == (6,):
        return pose_to_matrix(arr)
    if arr.shape == (4, 4):
        if not np.allclose(arr[3], [0, 0, 0, 1]):
            raise ValueError("4x4 pose must have last row [0, 0, 0, 1]")
        return arr.copy()
    if arr.shape == (16,):
        return as_pose_matrix(arr.reshape(4, 4))
    raise ValueError(f"pose must be 6 values [x,y,z,roll,yaw,pitch] or a 4x4 matrix, got shape {arr.shape}")


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (exact for rotations, no general inverse)."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.identity(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def sender_to_receiver(T_world_sender: np.ndarray, T_world_receiver: np.ndarray) -> np.ndarray:
    """4x4 transform taking points in the sender's frame to the receiver's frame."""
    return invert(T_world_receiver) @ T_world_sender


def transform_points(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to ``(N, >=3)`` points; extra columns (intensity) are kept."""
    out = np.array(points, copy=True)
    xyz = points[:, :3].astype(np.float64)
    out[:, :3] = (xyz @ T[:3, :3].T + T[:3, 3]).astype(points.dtype)
    return out


def yaw_of(T: np.ndarray) -> float:
    """Heading (radians) of a transform's x axis projected onto the ground plane."""
    return float(np.arctan2(T[1, 0], T[0, 0]))


def fit_rigid_2d(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """4x4 rotation about z plus ground-plane translation that takes ``src`` (N, 2) onto ``dst`` (N, 2)
    in the least-squares sense (Kabsch without scale); N >= 2 distinct points."""
    src, dst = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2 or len(src) < 2:
        raise ValueError(f"fit_rigid_2d needs two (N, 2) point sets with N >= 2, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    # the angle that maximises sum(b . R a): atan2 of the summed cross and dot products
    theta = np.arctan2(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    c, s = np.cos(theta), np.sin(theta)
    T = np.identity(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = mu_d - T[:2, :2] @ mu_s
    return T
