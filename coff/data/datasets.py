"""One entry point to every dataset coff reads: OPV2V, V2XSet, V2V4Real (OPV2V layout) and KITTI.

Every command opens its data with :func:`open_dataset`, so ``--format`` and ``--ego`` mean the same
thing everywhere.  Both dataset classes offer the same interface: ``scenarios()``,
``timestamps(scenario)``, ``cav_ids(scenario)``, ``frame(scenario, timestamp)``, ``len``, indexing
and iteration, and ``split_dir``.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from coff.data.errors import DataError
from coff.data.kitti import KittiDataset, looks_like_kitti
from coff.data.opv2v import OPV2VDataset

FORMATS = ("auto", "opv2v", "v2xset", "v2v4real", "kitti")
# OPV2V and V2XSet share one reading (world-frame vehicles); V2V4Real's are in each CAV's frame.
_FLAVOUR = {"auto": "auto", "opv2v": "opv2v", "v2xset": "opv2v", "v2v4real": "v2v4real"}


def detect_format(root: Path, split: str) -> str:
    """``kitti`` when ``root/split`` (or ``root``) holds a KITTI ``velodyne/`` folder, else ``auto``
    (the OPV2V layout, whose reader tells V2V4Real files from OPV2V ones by their pose)."""
    root = Path(root)
    return "kitti" if looks_like_kitti(root / split) or looks_like_kitti(root) else "auto"


def open_dataset(root: str | Path, split: str, format: str = "auto", ego: int | None = None,
                 max_senders: int | None = None, on_error: str = "raise"):
    """The dataset of ``root/split`` in ``format`` (``auto``: by its layout); see the module docstring.

    KITTI is read from ``root/split`` (KITTI's own ``training/`` / ``testing/``) or, when that
    folder does not exist, from ``root`` itself; its frames have one agent, id 0.
    """
    if format not in FORMATS:
        raise ValueError(f"--format must be one of {', '.join(FORMATS)}, got {format!r}")
    root = Path(root)
    if not root.exists():
        raise DataError(root, None, "dataset folder not found")
    if format == "kitti" or (format == "auto" and detect_format(root, split) == "kitti"):
        if ego not in (None, 0):
            raise ValueError(f"--ego {ego}: a KITTI frame has one agent, id 0")
        return KittiDataset(root, split if (root / split).is_dir() else None, on_error=on_error)
    return OPV2VDataset(root, split, max_senders=max_senders, on_error=on_error, ego=ego,
                        flavour=_FLAVOUR[format])


def add_dataset_arguments(parser: argparse.ArgumentParser) -> None:
    """``--format`` and ``--ego``, the same in every command that reads a dataset."""
    parser.add_argument("--format", choices=FORMATS, default="auto",
                        help="dataset format (default: from the layout; KITTI has velodyne/, "
                             "V2V4Real is told from OPV2V/V2XSet by its 4x4 lidar_pose)")
    parser.add_argument("--ego", type=int, default=None,
                        help="cav id of the receiver (default: OpenCOOD's choice, the first folder name "
                             "in string order, roadside units last)")


def dataset_from_args(args: argparse.Namespace, root: Path, split: str, **kwargs):
    """:func:`open_dataset` with the ``--format`` / ``--ego`` of a parsed command line."""
    return open_dataset(root, split, format=args.format, ego=args.ego, **kwargs)
