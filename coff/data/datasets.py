"""One entry point to every dataset coff reads: OPV2V, V2XSet, V2V4Real (OPV2V layout) and KITTI.

Every command opens its data with :func:`open_dataset`, so ``--format`` and ``--ego`` mean the same
thing everywhere.  Both dataset classes offer the same interface: ``scenarios()``,
``timestamps(scenario)``, ``cav_ids(scenario)``, ``frame(scenario, timestamp)``, ``len``, indexing
and iteration, and ``split_dir``.
"""
from __future__ import annotations

import argparse
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TypeVar

from coff.data.errors import DataError
from coff.data.kitti import KittiDataset, looks_like_kitti
from coff.data.opv2v import OPV2VDataset

FORMATS = ("auto", "opv2v", "v2xset", "v2v4real", "kitti")
KITTI_SPLITS = ("training", "testing")  # KITTI's own split folders, in the order a split is taken from them
DEFAULT_SPLIT = "test"  # the OPV2V layout's split when none is given
# OPV2V and V2XSet share one reading (world-frame vehicles); V2V4Real's are in each CAV's frame.
_FLAVOUR = {"auto": "auto", "opv2v": "opv2v", "v2xset": "opv2v", "v2v4real": "v2v4real"}
T = TypeVar("T")


def detect_format(root: Path, split: str) -> str:
    """``kitti`` when ``root/split`` (or ``root``) holds a KITTI ``velodyne/`` folder, else ``auto``
    (the OPV2V layout, whose reader tells V2V4Real files from OPV2V ones by their pose)."""
    root = Path(root)
    return "kitti" if looks_like_kitti(root / split) or looks_like_kitti(root) else "auto"


def resolve_split(root: str | Path, split: str | None, format: str = "auto") -> tuple[Path, str]:
    """``(root, split)`` to read; a ``split`` of None is taken from the layout.

    KITTI (``format`` kitti, or auto and a KITTI layout): ``training`` when ``root/training`` holds
    velodyne scans, else ``testing``, else the one split folder there is; a ``root`` that is itself
    a split folder becomes its parent and its name.  Other formats: ``test``.  A given ``split`` is
    returned as it is.
    """
    root = Path(root)
    if split is not None or not root.is_dir():  # a missing root: open_dataset says so
        return root, split or DEFAULT_SPLIT
    found = sorted(p.name for p in root.iterdir() if p.is_dir() and looks_like_kitti(p))
    if not (format == "kitti" or (format == "auto" and (found or looks_like_kitti(root)))):
        return root, DEFAULT_SPLIT
    preferred = [name for name in KITTI_SPLITS if name in found]
    if preferred or len(found) == 1:
        return root, (preferred or found)[0]
    if looks_like_kitti(root):
        return root.parent, root.name
    if found:
        raise DataError(root, None, f"several KITTI split folders ({', '.join(found)}): pass --split")
    raise DataError(root, None, "not a KITTI root: no training/velodyne/*.bin or testing/velodyne/*.bin "
                                "(nor velodyne/*.bin) in it")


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


_END = object()


def read_ahead(items: Iterable[T]) -> Iterator[T]:
    """``items`` in order, the next one read in a worker thread while the caller works on this one:
    reading a frame (its PCDs and YAML) then overlaps the inference on the last.  An error in the
    reading is raised here, at the item it belongs to."""
    iterator = iter(items)
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="read-ahead") as pool:
        pending = pool.submit(next, iterator, _END)
        while (item := pending.result()) is not _END:
            pending = pool.submit(next, iterator, _END)
            yield item
