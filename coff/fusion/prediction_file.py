"""The fields of a ``coff detect`` prediction file that ``coff eval --predictions`` reads back.

``coff detect`` (:mod:`coff.fusion.commands`) writes them and :mod:`coff.eval.predictions` checks
them, so they live in the lower stage of the two.
"""
from __future__ import annotations

from coff.geometry.grid import BEVGrid


def grid_record(grid: BEVGrid) -> dict:
    """The grid fields a prediction file carries (the evaluation range depends on them)."""
    return {"x_range": list(grid.x_range), "y_range": list(grid.y_range), "z_range": list(grid.z_range),
            "cell": grid.cell, "stride": grid.stride}
