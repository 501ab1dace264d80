"""LiDAR beam models: the shipped layouts and YAML loading."""
import numpy as np
import pytest

from coff.data.errors import DataError
from coff.sim.lidar import LidarModel


def test_vlp16_has_16_beams_from_minus_15_to_15_every_2_degrees():
    m = LidarModel.load("vlp16")
    np.testing.assert_allclose(m.elevations_deg, np.arange(-15, 16, 2))
    assert m.n_azimuth == 1800 and m.max_range == 100.0
    assert 1.7 <= m.mount_height <= 1.9


def test_hdl32_and_hdl64_layouts():
    m32 = LidarModel.load("hdl32")
    assert m32.n_beams == 32
    assert m32.elevations_deg.max() == pytest.approx(10.67) and m32.elevations_deg.min() == pytest.approx(-30.67)
    np.testing.assert_allclose(np.diff(m32.elevations_deg), 1.3333, atol=1e-3)
    m64 = LidarModel.load("hdl64")
    e = m64.elevations_deg
    assert m64.n_beams == 64 and m64.max_range == 120.0
    assert e.max() == pytest.approx(2.0) and e.min() == pytest.approx(-24.8)
    upper, lower = e[e > -8.5], e[e < -8.5]
    assert len(upper) == len(lower) == 32
    assert upper.min() == pytest.approx(-8.33) and lower.max() == pytest.approx(-8.83)
    assert 0.08 <= 360 / m64.n_azimuth <= 0.17 + 1e-3


def test_custom_yaml_round_trip_and_errors(tmp_path):
    import yaml
    path = tmp_path / "mine.yaml"
    path.write_text(yaml.safe_dump({"name": "mine", "elevation_blocks": [[5, -5, 6]], "azimuth_step_deg": 0.5,
                                    "max_range": 50.0, "mount_height": 1.75}))
    m = LidarModel.load(path)
    np.testing.assert_allclose(m.elevations_deg, [-5, -3, -1, 1, 3, 5])
    assert m.n_azimuth == 720 and m.mount_height == 1.75
    assert LidarModel(**m.to_dict()).to_dict() == m.to_dict()
    path.write_text(yaml.safe_dump({"name": "bad", "elevation_blocks": [[5, -5, 6]], "azimuth_step_deg": 0.5,
                                    "beams": 3}))
    with pytest.raises(DataError, match="beams"):
        LidarModel.load(path)
    path.write_text(yaml.safe_dump({"name": "bad", "azimuth_step_deg": 0.5}))
    with pytest.raises(DataError, match="elevation_blocks"):
        LidarModel.load(path)
    with pytest.raises(ValueError, match="unknown LiDAR"):
        LidarModel.load("hdl128")
