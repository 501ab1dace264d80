"""Polar pillar features (ModelConfig.point_axes): a turned sensor gives the same features, so the
pseudo-image turns with the sensor; the PointPillars (sensor-axes) features do not."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from coff.geometry.grid import BEVGrid
from coff.model.config import ModelConfig
from coff.model.encoder import PillarEncoder
from coff.model.voxelize import PillarVoxelizer

GRID = BEVGrid(x_range=(-25.6, 25.6), y_range=(-12.8, 12.8))  # centred: a 180-degree turn maps pillars onto pillars


def _cloud(n=3000, seed=0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    xy = rng.uniform([-25.0, -12.5], [25.0, 12.5], size=(n, 2))
    xy = np.round(xy / 0.4) * 0.4 + rng.uniform(0.02, 0.38, size=(n, 2))  # never on a pillar border
    pts = np.column_stack([xy, rng.uniform(-2.5, 0.5, n), rng.uniform(0, 1, n)])
    return torch.from_numpy(pts.astype(np.float32))


def _pseudo_image(points: torch.Tensor, axes: str) -> torch.Tensor:
    torch.manual_seed(0)
    encoder = PillarEncoder(GRID, 8).eval()
    with torch.no_grad():
        return encoder(PillarVoxelizer(GRID, 32, True, axes)([points]))[0]  # (C, ny, nx)


def _turned_half(points: torch.Tensor) -> torch.Tensor:
    out = points.clone()
    out[:, :2] = -out[:, :2]
    return out


def test_polar_features_turn_with_the_sensor():
    cloud = _cloud()
    image = _pseudo_image(cloud, "polar")
    turned = _pseudo_image(_turned_half(cloud), "polar")
    torch.testing.assert_close(turned, torch.flip(image, dims=(1, 2)), atol=2e-5, rtol=1e-4)


def test_sensor_axes_features_do_not():
    cloud = _cloud()
    image = _pseudo_image(cloud, "sensor")
    turned = _pseudo_image(_turned_half(cloud), "sensor")
    assert (turned - torch.flip(image, dims=(1, 2))).abs().max() > 0.1


def test_polar_range_feature_is_the_distance_to_the_sensor():
    points = torch.tensor([[3.1, 4.1, -1.0, 0.5]])
    features = PillarVoxelizer(GRID, 32, True, "polar")([points]).features
    assert features[0, 0].item() == pytest.approx(float(np.hypot(3.1, 4.1)), rel=1e-6)
    assert features[0, 1].item() == pytest.approx(0.0, abs=1e-6)


def test_unknown_point_axes_are_refused():
    with pytest.raises(ValueError, match="point_axes"):
        ModelConfig(point_axes="world")
