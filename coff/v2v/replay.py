"""The replay a node runs on: a dataset's frames for one agent, read one ahead, on a clock.

``Clock``: generation / reception time, the wall clock or the frame's place in the replay; a
``ReplayPacer`` keeps a receiver's replay on the wall clock (frames skipped when it falls behind);
``open_dataset`` checks a node's dataset flags before anything slow starts.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from coff.data.errors import DataError
from coff.data.opv2v import OPV2VDataset
from coff.data.types import AgentObservation

FRAME_PERIOD_NS = 100_000_000  # 10 Hz
CLOCKS = ("wall", "frame")


class Clock:
    """Generation / reception time: wall time or the frame's place in the replay."""

    def __init__(self, mode: str = "wall"):
        if mode not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {mode!r}")
        self.mode = mode

    def now(self, frame_index: int) -> int:
        return time.time_ns() if self.mode == "wall" else frame_index * FRAME_PERIOD_NS


def _ms(seconds: float) -> float:
    return round(seconds * 1e3, 3)


_MAX_LISTED = 20  # how many names an error lists before it just counts


def _listing(names) -> str:
    names = [str(n) for n in names]
    if not names:
        return "none"
    more = f" and {len(names) - _MAX_LISTED} more" if len(names) > _MAX_LISTED else ""
    return ", ".join(names[:_MAX_LISTED]) + more


def _folder_names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.is_dir() and not p.name.startswith("."))


def open_dataset(data: str, split: str, scenario: str, cav: int,
                  frames: int | None) -> tuple[OPV2VDataset, list[str]]:
    """The dataset and this node's frame timestamps; a DataError naming the flag for any bad one.

    Runs before the detector is loaded or a Zenoh session opens, so a typo fails at once.
    """
    root = Path(data)
    if not root.is_dir():
        raise DataError(root, "--data", "is a file, expected an OPV2V-layout dataset folder" if root.exists()
                        else "no such folder (expected an OPV2V-layout dataset root)")
    if not (root / split).is_dir():
        raise DataError(root, "--split", f"no split folder {split!r} here (splits: {_listing(_folder_names(root))})")
    if frames is not None and frames < 1:
        raise ValueError(f"--frames {frames}: expected a number of frames >= 1")
    dataset = OPV2VDataset(root, split)
    if scenario not in dataset.scenarios():
        raise DataError(dataset.split_dir, "--scenario",
                        f"no scenario {scenario!r} (scenarios: {_listing(dataset.scenarios())})")
    cavs = dataset.cav_ids(scenario)
    if cav not in cavs:
        raise DataError(dataset.split_dir / scenario, "--cav",
                        f"no cav {cav} in scenario {scenario!r} (cavs: {_listing(cavs)})")
    stamps = dataset.timestamps(scenario)
    if not stamps:
        raise DataError(dataset.split_dir / scenario, "--scenario",
                        "no frame is complete (pcd and yaml) for every cav")
    return dataset, stamps if frames is None else stamps[:frames]


class Prefetched:
    """A replay's frames read one ahead in a thread: reading a PCD and its YAML (~10-30 ms) is the
    replay's cost, not a vehicle's, and must not make the vehicle fall behind its 10 Hz schedule.

    The next frame is read only when the node says it is idle (:meth:`read_ahead`, after a frame's
    work): the reader holds the GIL for most of its read, and a read beside the encode made the
    encode's small torch ops wait for it (a receiver's own encode 14 -> 83 ms beside a reader that
    never stopped; docs/benchmarks.md, "The V2V fleet on loopback (360°)").
    """

    def __init__(self, dataset: OPV2VDataset, scenario: str, cav: int, stamps: list[str]):
        self.dataset, self.scenario, self.cav = dataset, scenario, cav
        self._next = dict(zip(stamps, stamps[1:]))
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="replay")
        self._ahead = {stamps[0]: self._pool.submit(dataset.agent, scenario, cav, stamps[0])} if stamps else {}

    def agent(self, scenario: str, cav: int, stamp: str) -> AgentObservation:
        """Frame ``stamp``: read ahead already, or read now."""
        if (scenario, cav) != (self.scenario, self.cav) or stamp not in self._ahead:
            return self.dataset.agent(scenario, cav, stamp)
        return self._ahead.pop(stamp).result()

    def read_ahead(self, stamp: str) -> None:
        """Start reading the frame after ``stamp`` (the node is done with ``stamp`` and about to wait)."""
        nxt = self._next.get(stamp)
        if nxt is not None and nxt not in self._ahead:
            self._ahead[nxt] = self._pool.submit(self.dataset.agent, self.scenario, self.cav, nxt)

    def skip(self, stamp: str) -> None:
        """Leave ``stamp`` out without waiting for it, and read the next one ahead."""
        ahead = self._ahead.pop(stamp, None)
        if ahead is not None:
            ahead.cancel()
        self.read_ahead(stamp)

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


class ReplayPacer:
    """The receiver's replay on the wall clock: frame i is captured at start + i / rate.

    A receiver slower than the rate does not drift behind its own LiDAR: when it is free and the
    next frame is captured already, it skips this one (a LiDAR driver hands over its newest scan).
    ``rate`` 0: no pacing, back to back, nothing skipped (also for ``--clock frame``).
    """

    def __init__(self, rate: float, frames: int, clock=time.monotonic, sleep=time.sleep, wall_ns=time.time_ns):
        self.period = 1.0 / rate if rate > 0 else 0.0
        self.frames, self._clock, self._sleep = frames, clock, sleep
        self.start, self.start_ns = clock(), wall_ns()

    def _capture_s(self, index: int) -> float:
        return self.start + index * self.period

    def skips(self, index: int) -> bool:
        """True when frame ``index`` is to be skipped (its successor is captured); else sleeps until its capture."""
        if not self.period:
            return False
        now = self._clock()
        if index + 1 < self.frames and now >= self._capture_s(index + 1):
            return True
        if now < self._capture_s(index):
            self._sleep(self._capture_s(index) - now)
        return False

    def behind_ms(self, index: int) -> float:
        """How long ago frame ``index`` was captured (0 unpaced)."""
        return _ms(max(0.0, self._clock() - self._capture_s(index))) if self.period else 0.0

    def capture_ns(self, index: int) -> int | None:
        """Frame ``index``'s capture on the wall clock; None unpaced (captured when its processing starts)."""
        return self.start_ns + round(index * self.period * 1e9) if self.period else None
