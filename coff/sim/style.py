"""Domain randomisation: one scene's draw of everything the real world varies.

Each scene draws its own terrain (camber, kerb, grade), reflectivities (paint fades, asphalt is
new or worn, leaves wet or dry), clutter densities and sensor unit (detection range, random loss,
range noise, each laser's calibration residual) from its own random stream, so the layout and the
traffic of a seed stay the same whatever the style.  ``realistic=False`` gives the clean world of
coff's first simulator (flat ground, no clutter, plain sensor) for ablations.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from coff.sim.lidar import LidarModel
from coff.sim.materials import MATERIALS, REFLECTIVITY

REFLECTIVITY_SPREAD = 0.25  # log-normal sigma of a material's reflectivity between scenes
ELEVATION_JITTER_DEG = 0.05  # per-laser calibration residual


@dataclass
class SceneStyle:
    """Realism settings of one scene (see :func:`sample_style`)."""

    realistic: bool = True
    camber: float = 0.02  # road cross-fall
    kerb_height: float = 0.15
    grade: float = 0.0  # longitudinal slope along x
    verge_slope: float = 0.0
    reflectivity: np.ndarray = field(default_factory=lambda: REFLECTIVITY.copy())
    clutter: float = 1.0  # density multiplier of street furniture and vegetation
    pedestrians: float = 3.0  # per 100 m of walkway
    cyclists: float = 0.8
    detect_range_scale: float = 1.0
    dropout: float | None = None  # None: the LiDAR model's
    range_noise_scale: float = 1.0
    elevation_offsets_deg: np.ndarray | None = None

    def lidar(self, model: LidarModel) -> LidarModel:
        """``model`` as this scene's unit of it."""
        if not self.realistic:
            return dataclasses.replace(model, beam_divergence_mrad=0.0, detect_range=1e6, sweep_sectors=1)
        return dataclasses.replace(
            model, detect_range=model.detect_range * self.detect_range_scale,
            dropout=model.dropout if self.dropout is None else self.dropout,
            range_noise=model.range_noise * self.range_noise_scale)

    def to_dict(self) -> dict:
        """What data_protocol.yaml records of the draw."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["reflectivity"] = {m.name: round(float(r), 4) for m, r in zip(MATERIALS, self.reflectivity)}
        d["elevation_offsets_deg"] = None if self.elevation_offsets_deg is None else \
            [round(float(v), 4) for v in self.elevation_offsets_deg]
        return {k: (round(float(v), 5) if isinstance(v, float) else v) for k, v in d.items()}


def sample_style(rng: np.random.Generator, n_beams: int, realistic: bool = True) -> SceneStyle:
    """A random style; the clean one has no draws."""
    if not realistic:
        return SceneStyle(realistic=False, camber=0.0, kerb_height=0.0, clutter=0.0, pedestrians=0.0, cyclists=0.0)
    gain = np.exp(rng.normal(0.0, REFLECTIVITY_SPREAD, len(MATERIALS)))
    return SceneStyle(
        realistic=True, camber=float(rng.uniform(0.01, 0.03)), kerb_height=float(rng.uniform(0.10, 0.18)),
        grade=float(rng.uniform(-0.02, 0.02)), verge_slope=float(rng.uniform(-0.05, 0.08)),
        reflectivity=np.clip(REFLECTIVITY * gain, 0.01, 0.95), clutter=float(rng.uniform(0.5, 1.5)),
        pedestrians=float(rng.uniform(0.5, 6.0)), cyclists=float(rng.uniform(0.0, 1.5)),
        detect_range_scale=float(rng.uniform(0.8, 1.2)), dropout=float(rng.uniform(0.005, 0.04)),
        range_noise_scale=float(rng.uniform(0.8, 1.5)),
        elevation_offsets_deg=rng.normal(0.0, ELEVATION_JITTER_DEG, n_beams))
