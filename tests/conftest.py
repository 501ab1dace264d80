"""Fixtures shared by every test folder."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from formats import as_roadside_unit, simulated_frames, write_kitti, write_v2v4real
from coff.data.opv2v import write_frame


@pytest.fixture(scope="session")
def format_roots(tmp_path_factory) -> dict[str, Path]:
    """{format: dataset root} of the same two simulated frames; the split is ``test`` (KITTI: ``training``)."""
    frames = simulated_frames()
    roots = {name: tmp_path_factory.mktemp(name) for name in ("opv2v", "v2xset", "v2v4real", "kitti")}
    for k, frame in enumerate(frames):
        write_frame(roots["opv2v"], "test", frame)
        write_frame(roots["v2xset"], "test", as_roadside_unit(frame))
        write_v2v4real(roots["v2v4real"], "test", frame)
        write_kitti(roots["kitti"], frame, f"{k:06d}")
    return roots


@pytest.fixture
def one_thread():
    """One torch thread: the shared 2-core CPU is oversubscribed during tests, and OpenMP spin waits cost more."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
