"""The bird's-eye-view grid shared by the voxeliser, the feature map, the warp and the wire.

Every vehicle perceives all around it: the default grid is centred on the sensor, x in
[-70.4, 70.4] m, y in [-40, 40] m (as OPV2V, V2V4Real and OpenCOOD's configs).  The CoFF paper's
range, KITTI's front crop x in [0, 70.4] m, stays as a named *evaluation region*
(:data:`EVAL_REGIONS`): the ``paper`` protocol scores every method there.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np


@dataclass(frozen=True)
class BEVGrid:
    """A metric BEV range and cell size; ``stride`` is the backbone's downsampling of the map."""

    x_range: tuple[float, float] = (-70.4, 70.4)
    y_range: tuple[float, float] = (-40.0, 40.0)
    z_range: tuple[float, float] = (-3.0, 1.0)
    cell: float = 0.4
    stride: int = 2
    nx: int = field(init=False)  # voxel columns along x
    ny: int = field(init=False)  # voxel rows along y

    def __post_init__(self):
        for name in ("x_range", "y_range", "z_range"):
            lo, hi = getattr(self, name)
            if not hi > lo:
                raise ValueError(f"BEVGrid.{name}: upper bound must exceed lower bound, got {(lo, hi)}")
            object.__setattr__(self, name, (float(lo), float(hi)))
        if self.cell <= 0 or self.stride < 1:
            raise ValueError("BEVGrid: cell must be > 0 and stride >= 1")
        nx = round((self.x_range[1] - self.x_range[0]) / self.cell)
        ny = round((self.y_range[1] - self.y_range[0]) / self.cell)
        if nx % self.stride or ny % self.stride:
            raise ValueError(f"BEVGrid: {nx}x{ny} voxels are not divisible by stride {self.stride}")
        object.__setattr__(self, "nx", nx)
        object.__setattr__(self, "ny", ny)

    @property
    def map_cell(self) -> float:
        """Metric size of one feature-map cell (voxel cell times backbone stride)."""
        return self.cell * self.stride

    @property
    def map_shape(self) -> tuple[int, int]:
        """(H, W) of the feature map: rows along y, columns along x."""
        return self.ny // self.stride, self.nx // self.stride

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """Metric (x, y) of every feature-map cell centre, each of shape (H, W)."""
        H, W = self.map_shape
        xs = self.x_range[0] + (np.arange(W) + 0.5) * self.map_cell
        ys = self.y_range[0] + (np.arange(H) + 0.5) * self.map_cell
        return np.meshgrid(xs, ys)

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """Mask of (N, >=2) points whose x, y lie inside the range."""
        return (
            (xy[:, 0] >= self.x_range[0]) & (xy[:, 0] < self.x_range[1])
            & (xy[:, 1] >= self.y_range[0]) & (xy[:, 1] < self.y_range[1])
        )

    def to_dict(self) -> dict:
        return {"x_range": list(self.x_range), "y_range": list(self.y_range),
                "z_range": list(self.z_range), "cell": self.cell, "stride": self.stride}


# Named evaluation regions in the receiver's frame: "grid" is the receiver's whole grid; "paper" is the
# CoFF paper's KITTI front crop (its VoxelNet range).  A region only restricts what is scored (the
# counted GT and the detections); the network still runs on its own grid.
PAPER_REGION = {"x_range": (0.0, 70.4), "y_range": (-40.0, 40.0)}
EVAL_REGIONS: Mapping[str, Mapping[str, tuple[float, float]] | None] = {"grid": None, "paper": PAPER_REGION}


def region_mask(xy: np.ndarray, region: str) -> np.ndarray:
    """(N,) bool: the (N, >=2) receiver-frame points inside the named evaluation region."""
    if region not in EVAL_REGIONS:
        raise ValueError(f"unknown evaluation region {region!r}; choose from {tuple(EVAL_REGIONS)}")
    bounds = EVAL_REGIONS[region]
    if bounds is None or len(xy) == 0:
        return np.ones(len(xy), dtype=bool)
    (x0, x1), (y0, y1) = bounds["x_range"], bounds["y_range"]
    return (xy[:, 0] >= x0) & (xy[:, 0] < x1) & (xy[:, 1] >= y0) & (xy[:, 1] < y1)
