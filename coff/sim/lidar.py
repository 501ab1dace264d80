"""Spinning LiDAR beam models (VLP-16, HDL-32E, HDL-64E, or any YAML of the same shape)."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import yaml

from coff.data.errors import DataError, build_dataclass

LIDAR_DIR = Path(__file__).with_name("lidars")
BUILTIN_LIDARS = ("vlp16", "hdl32", "hdl64")


@dataclass
class LidarModel:
    """A spinning LiDAR: beam elevations, azimuth step, range limits, mount height and noise."""

    name: str
    elevation_blocks: list  # [[top_deg, bottom_deg, count], ...], evenly spaced inclusive
    azimuth_step_deg: float
    max_range: float = 100.0
    min_range: float = 0.9
    mount_height: float = 1.8  # metres above the ground (the sensor frame origin)
    range_noise: float = 0.02  # gaussian sigma along the ray, metres
    dropout: float = 0.07  # share of returns dropped at random
    intensity_noise: float = 0.03
    elevations_deg: np.ndarray = field(init=False, repr=False)  # (E,) ascending
    n_azimuth: int = field(init=False)

    def __post_init__(self):
        blocks = [np.linspace(float(top), float(bottom), int(count)) for top, bottom, count in self.elevation_blocks]
        if not blocks or any(len(b) == 0 for b in blocks):
            raise ValueError(f"LidarModel {self.name}: elevation_blocks must list [top, bottom, count] rows")
        self.elevations_deg = np.sort(np.concatenate(blocks))
        if self.azimuth_step_deg <= 0 or self.max_range <= self.min_range:
            raise ValueError(f"LidarModel {self.name}: need azimuth_step_deg > 0 and max_range > min_range")
        # A whole number of columns per turn, so the scan closes on itself without a seam.
        self.n_azimuth = int(round(360.0 / self.azimuth_step_deg))

    @property
    def n_beams(self) -> int:
        return len(self.elevations_deg)

    def ray_angles(self) -> tuple[np.ndarray, np.ndarray]:
        """(E,) elevations and (A,) azimuths in radians; azimuth j is j * 2pi / A from +x towards +y."""
        azimuths = np.arange(self.n_azimuth) * (2 * np.pi / self.n_azimuth)
        return np.radians(self.elevations_deg), azimuths

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("elevations_deg")
        d.pop("n_azimuth")
        d["elevation_blocks"] = [[float(a), float(b), int(c)] for a, b, c in self.elevation_blocks]
        return d

    @classmethod
    def from_yaml(cls, path: str | Path) -> "LidarModel":
        """Read a LiDAR model from a YAML file with this class's fields."""
        path = Path(path)
        try:
            raw = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as err:
            raise DataError(path, None, f"cannot read LiDAR model: {err}") from err
        if not isinstance(raw, dict):
            raise DataError(path, None, "LiDAR model must be a mapping")
        for key in ("name", "elevation_blocks", "azimuth_step_deg"):
            if key not in raw:
                raise DataError(path, key, "missing required field")
        return build_dataclass(cls, raw, path)

    @classmethod
    def load(cls, name_or_path: str | Path) -> "LidarModel":
        """A built-in model by name (vlp16, hdl32, hdl64) or a YAML file path."""
        if str(name_or_path) in BUILTIN_LIDARS:
            return cls.from_yaml(LIDAR_DIR / f"{name_or_path}.yaml")
        path = Path(name_or_path)
        if not path.exists():
            raise ValueError(f"unknown LiDAR {name_or_path!r}: not one of {BUILTIN_LIDARS} nor a YAML file")
        return cls.from_yaml(path)
