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
    intensity_noise: float = 0.15  # sigma of the multiplicative (log-normal) intensity noise
    beam_divergence_mrad: float = 3.0  # full angle; sets mixed pixels at edges and range spread on slopes
    detect_reflectivity: float = 0.10  # a surface of this reflectivity at normal incidence ...
    detect_range: float = 50.0  # ... is detected half the time at this range (datasheet range figure)
    detect_softness: float = 0.6  # width of the detection threshold, in log signal
    incidence_exponent: float = 0.5  # signal ~ cos(incidence)^k: rough asphalt and paint are not Lambertian
    rotation_hz: float = 10.0
    sweep_sectors: int = 8  # the sweep is cast in this many time steps (motion during the sweep)
    azimuth_offsets_deg: list = field(default_factory=list)  # per-laser rotational offsets, repeated over beams
    elevations_deg: np.ndarray = field(init=False, repr=False)  # (E,) ascending
    n_azimuth: int = field(init=False)

    def __post_init__(self):
        blocks = [np.linspace(float(top), float(bottom), int(count)) for top, bottom, count in self.elevation_blocks]
        if not blocks or any(len(b) == 0 for b in blocks):
            raise ValueError(f"LidarModel {self.name}: elevation_blocks must list [top, bottom, count] rows")
        self.elevations_deg = np.sort(np.concatenate(blocks))
        if self.azimuth_step_deg <= 0 or self.max_range <= self.min_range:
            raise ValueError(f"LidarModel {self.name}: need azimuth_step_deg > 0 and max_range > min_range")
        if self.sweep_sectors < 1 or self.rotation_hz <= 0 or self.detect_range <= 0 or self.detect_softness <= 0:
            raise ValueError(f"LidarModel {self.name}: need sweep_sectors >= 1 and rotation_hz, detect_range, "
                             "detect_softness > 0")
        if self.azimuth_offsets_deg and self.n_beams % len(self.azimuth_offsets_deg):
            raise ValueError(f"LidarModel {self.name}: azimuth_offsets_deg has {len(self.azimuth_offsets_deg)} "
                             f"values, which does not divide the {self.n_beams} beams")
        # A whole number of columns per turn, so the scan closes on itself without a seam.
        self.n_azimuth = int(round(360.0 / self.azimuth_step_deg))

    @property
    def n_beams(self) -> int:
        return len(self.elevations_deg)

    def beam_azimuth_offsets(self) -> np.ndarray:
        """(E,) rotational offset of each beam in degrees (the pattern repeats over the beams)."""
        if not self.azimuth_offsets_deg:
            return np.zeros(self.n_beams)
        return np.resize(np.asarray(self.azimuth_offsets_deg, dtype=np.float64), self.n_beams)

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
