"""`coff eval --workers N`: the frames shared by processes give the numbers and figures of one process."""
import argparse
import json

import pytest

from coff.cli import main
from coff.eval.commands import _workers
from coff.eval.parallel import MIN_FRAMES_PER_WORKER, resolve_workers


def _untimed(value):
    """``value`` without its wall-clock fields (``ms_per_sender`` and the like), which differ run to run."""
    if isinstance(value, dict):
        return {k: _untimed(v) for k, v in value.items() if not k.startswith("ms") and "_ms" not in k}
    return value


def _metrics(folder):
    doc = json.loads((folder / "metrics.json").read_text())
    return doc["methods"], _untimed(doc["channel"]), doc["config"]["workers"]


def test_two_workers_give_one_process_numbers(format_roots, tmp_path, one_thread):
    # A noisy, lossy channel and the defence on: every per-frame seed and gate must follow the frame, not the worker.
    base = ["eval", "--data", str(format_roots["opv2v"]), "--split", "test", "--no-studies", "--bootstrap", "0",
            "--device", "cpu", "--backend", "torch", "--pose-noise", "0.3,0.3", "--drop", "0.2", "--seed", "3"]
    assert main(base + ["--workers", "1", "--out", str(tmp_path / "one")]) == 0
    assert main(base + ["--workers", "2", "--out", str(tmp_path / "two")]) == 0
    one, two = _metrics(tmp_path / "one"), _metrics(tmp_path / "two")
    assert one[2] == 1 and two[2] == 2
    assert one[0] == two[0] and one[1] == two[1]
    assert one[0]["fcooper"]["all"]["all"]["gt"] > 0  # the frames had cars to score
    figures = {p.name for p in (tmp_path / "one" / "figures").glob("*.png")}
    assert any(name.startswith("bev_") for name in figures)  # a showcase frame was drawn by a worker
    assert figures == {p.name for p in (tmp_path / "two" / "figures").glob("*.png")}


def test_auto_workers():
    many = 4 * MIN_FRAMES_PER_WORKER
    assert resolve_workers("auto", "cuda", many) == 1  # the GPU is the worker
    assert resolve_workers("auto", "cpu", MIN_FRAMES_PER_WORKER - 1) == 1  # too few frames to pay a start-up
    assert 1 <= resolve_workers("auto", "cpu", many) <= 4
    assert resolve_workers(3, "cpu", 1) == 3  # a number is taken as given
    with pytest.raises(ValueError, match="--workers"):
        resolve_workers(0, "cpu", many)


def test_workers_flag():
    assert _workers("auto") == "auto" and _workers("2") == 2
    for bad in ("0", "-1", "two"):
        with pytest.raises(argparse.ArgumentTypeError, match="auto"):
            _workers(bad)
