"""A frame sequence that keeps what it has read: in memory (up to a budget) and, optionally, on disk.

Reading an OPV2V frame is mostly YAML parsing (about 0.7 s for a frame of three agents), which a
training run repeats every epoch and every run of a study repeats again.  The disk tier stores each
frame once as a pickle under a folder the user names (never inside the dataset); two runs side by side
share it.  A frame's key holds the dataset's root, split, reading options, scenario and timestamp and
the scenario folder's modification time, so a scenario written again is read again.  Frames are
never changed in place (augmentation returns new ones), so a cached frame is the frame read again.
"""
from __future__ import annotations

import hashlib
import os
import pickle
from pathlib import Path
from typing import Sequence

from coff.data.types import CoopFrame


class CachedFrames(Sequence):
    """``frames`` behind a memory cache of ``max_gb`` of points and an optional ``disk`` folder."""

    def __init__(self, frames: Sequence[CoopFrame], max_gb: float = 0.0, disk: str | Path | None = None):
        self.frames, self.budget, self.held = frames, int(max_gb * 1e9), 0
        self.disk = None if disk is None else Path(disk)
        self._memory: dict[int, CoopFrame] = {}

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> CoopFrame:
        frame = self._memory.get(index)
        if frame is None:
            frame = self._from_disk(index)
            size = sum(a.points.nbytes for a in frame.agents)
            if self.held + size <= self.budget:
                self._memory[index], self.held = frame, self.held + size
        return frame

    def _from_disk(self, index: int) -> CoopFrame:
        key = frame_key(self.frames, index) if self.disk is not None else None
        if key is None:
            return self.frames[index]
        path = self.disk / f"{key}.pkl"
        try:
            with open(path, "rb") as f:
                return pickle.load(f)
        except (OSError, EOFError, pickle.UnpicklingError):
            pass  # not there yet, or torn by a killed run: read it again
        frame = self.frames[index]
        self.disk.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            pickle.dump(frame, f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, path)  # atomic: a reader sees the whole file or none
        return frame


def frame_key(frames, index: int) -> str | None:
    """A stable key of frame ``index`` of an OPV2V-layout dataset (None for other sequences)."""
    split_dir = getattr(frames, "split_dir", None)
    if not hasattr(frames, "frame_id") or split_dir is None:
        return None
    scenario, timestamp = frames.frame_id(index)
    stamp = (split_dir / scenario).stat().st_mtime_ns
    options = (getattr(frames, "max_senders", None), getattr(frames, "ego", None), getattr(frames, "flavour", None))
    text = f"{Path(split_dir).resolve()}|{scenario}|{timestamp}|{stamp}|{options}"
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def cached(frames: Sequence[CoopFrame], max_gb: float = 0.0, disk: str | Path | None = None) -> Sequence[CoopFrame]:
    """``frames`` behind a :class:`CachedFrames` (unchanged when neither tier is asked for)."""
    return CachedFrames(frames, max_gb, disk) if max_gb > 0 or disk is not None else frames
