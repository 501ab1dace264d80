"""Frames across worker processes, for ``coff eval --workers N``.

Why processes: on a CPU with more cores than torch's intra-op threads use well, N processes of a
few threads can infer more frames per second than one of many threads (not measured here: the
project's machine has 2 cores).  On that machine
they do not (two one-thread workers take the wall time of one two-thread process: docs/benchmarks.md,
"`coff eval` wall time (360°)"), so the default is one process.

How the frames are shared: frame ``i`` (in the order the split is read) goes to worker ``i % N``,
each worker its own single-process pool, so every worker sees the same frames in the same order on
every run.  That keeps the results independent of timing, the int8 calibration of each worker (its
first inputs) the same from run to run, and so its cached graphs reused.  The main process reads and
perturbs the frames (the channel's per-frame seeds make that order-free anyway), collects the records
in frame order and writes the report, whose figures the workers draw.  Each worker loads the
protocol's weights itself, with the backend and precision of the command.
"""
from __future__ import annotations

import collections
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

import torch

from coff.channel.perturb import Perturbation
from coff.data.types import CoopFrame
from coff.eval.records import EvalConfig, FrameRecord, Showcase
from coff.fusion.config import FusionConfig
from coff.fusion.defence import DefenceConfig

MIN_FRAMES_PER_WORKER = 8  # below this a worker's start-up (torch, the weights) costs more than it saves
QUEUED_PER_WORKER = 2  # frames waiting per worker: enough to keep it busy, few enough to bound memory

__all__ = ["FramePool", "WeightLoader", "WorkerSetup", "resolve_workers"]


@dataclass(frozen=True)
class WeightLoader:
    """The arguments of :func:`coff.eval.protocols.load_weight_set`, to load the same weights in a worker."""

    protocol: str
    weights: str | Path
    trained_weights: str | Path | None
    weights_dir: Path | None
    device: str
    align: str | None

    def load(self):
        from coff.eval.protocols import load_weight_set

        return load_weight_set(self.protocol, self.weights, self.trained_weights, self.weights_dir, self.device,
                               self.align)[0]


@dataclass(frozen=True)
class WorkerSetup:
    """Everything a worker needs to run :func:`coff.eval.experiments.frame_result` as the main process would."""

    loader: WeightLoader
    fusion_cfg: FusionConfig
    cfg: EvalConfig
    perturbation: Perturbation | None
    defence: DefenceConfig | None
    backend: str
    precision: str
    threads: int


def usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def resolve_workers(requested: str | int, device: str, n_frames: int) -> int:
    """``--workers``: a number >= 1, or "auto": one per usable CPU (at most torch's thread count) on a CPU,
    with at least :data:`MIN_FRAMES_PER_WORKER` frames each; one on CUDA (the GPU is the worker)."""
    if requested != "auto":
        workers = int(requested)
        if workers < 1:
            raise ValueError(f"--workers must be >= 1 or auto, got {requested}")
        return workers
    if device != "cpu":
        return 1
    return max(1, min(usable_cpus(), torch.get_num_threads(), n_frames // MIN_FRAMES_PER_WORKER))


# One worker's state, set once by _start_worker in that process.
_worker: dict = {}


def _start_worker(setup: WorkerSetup, frame_result: Callable) -> None:
    from coff.eval.protocols import build_variants
    from coff.model.runtime import keep_freed_memory, set_default_backend, set_default_precision

    torch.set_num_threads(setup.threads)
    keep_freed_memory()
    set_default_backend(setup.backend)
    set_default_precision(setup.precision)
    weights = setup.loader.load()
    _worker.update(setup=setup, weights=weights, variants=build_variants(setup.fusion_cfg, setup.cfg, weights),
                   shown={}, frame_result=frame_result)


def _run_frame(frame: CoopFrame, lidar: str) -> tuple[FrameRecord, Showcase | None]:
    setup = _worker["setup"]
    return _worker["frame_result"](_worker["weights"], frame, _worker["variants"], setup.fusion_cfg, setup.cfg, lidar,
                                   setup.perturbation, setup.defence, _worker["shown"])


class FramePool:
    """``workers`` single-process pools: frame ``i`` runs on pool ``i % workers``; then they draw the figures.

    The processes start on the first frame and stay up until :meth:`close`, so the report's figures are
    drawn by processes that have imported everything already."""

    def __init__(self, setup: WorkerSetup, workers: int, frame_result: Callable):
        """``frame_result`` is :func:`coff.eval.experiments.frame_result` (passed in: that module imports this one)."""
        context = multiprocessing.get_context("spawn")  # a forked torch (its OpenMP pool) can hang the child
        self.pools = [ProcessPoolExecutor(1, mp_context=context, initializer=_start_worker,
                                         initargs=(setup, frame_result))
                      for _ in range(workers)]

    def results(self, frames: Iterable[CoopFrame],
                lidar_of: dict[str, str]) -> Iterator[tuple[FrameRecord, Showcase | None]]:
        """(record, showcase or None) of every frame, in frame order.

        A worker draws the showcase of the first frames of each kind it sees, so the first ones of the
        whole split are among them (the caller keeps those)."""
        pending = collections.deque()
        try:
            for i, frame in enumerate(frames):
                pool = self.pools[i % len(self.pools)]
                pending.append(pool.submit(_run_frame, frame, lidar_of.get(frame.scenario, "")))
                if len(pending) >= QUEUED_PER_WORKER * len(self.pools):
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            for future in pending:
                future.cancel()

    def draw(self, jobs: Sequence[Callable[[], Path]]) -> list[Path]:
        """Run each figure job (a picklable callable that writes one PNG and returns its path) on the workers."""
        futures = [self.pools[k % len(self.pools)].submit(job) for k, job in enumerate(jobs)]
        return [future.result() for future in futures]

    def close(self) -> None:
        for pool in self.pools:
            pool.shutdown(wait=True, cancel_futures=True)
