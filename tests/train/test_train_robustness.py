"""Training survives the user: Ctrl-C / SIGTERM save and resume exactly, wall-time checkpoints,
torn metrics rows, bad numbers, and runs that must not be overwritten."""
import dataclasses
import json
import math
import signal
from collections.abc import Sequence

import pytest
import torch

from coff.cli import main
from coff.data.errors import DataError
from coff.model.config import TrainConfig, load_config, save_config
from coff.train import checkpoint as ckpt
from coff.train import loop
from coff.train.loop import TrainingInterrupted, train
from coff.train.synthetic import synthetic_frames, tiny_model_config


FRAMES = synthetic_frames(6, seed=7, points_per_box=150, ground_points=1500)
# 3 steps per epoch: an interrupt at step 4 resumes inside the second epoch
CFG = TrainConfig(batch_size=2, steps=6, lr=2e-3, ckpt_every=100, ckpt_minutes=0, log_every=1, val_every=0, seed=3)
MODEL = tiny_model_config()


def _train(out, frames=FRAMES, cfg=CFG, **kwargs):
    return train(MODEL, cfg, frames, out, fusion="fcooper", device="cpu", progress=False, **kwargs)


def _curve(out):
    return [{k: v for k, v in r.items() if k != "time_s"} for r in ckpt.read_metrics(out)]


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    out = tmp_path_factory.mktemp("straight")
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # the same as the runs it is compared with (float sums depend on threads)
    try:
        result = _train(out)
    finally:
        torch.set_num_threads(before)
    return result.detector.state_dict(), result.seen, _curve(out)


def _assert_same_run(straight, resumed, out, seen_before):
    weights, seen, curve = straight
    state = resumed.detector.state_dict()
    assert resumed.step == 6 and state.keys() == weights.keys()
    for key in weights:
        assert torch.equal(state[key], weights[key]), key
    assert seen_before + resumed.seen == seen
    assert _curve(out) == curve


class Interrupting(Sequence):
    """FRAMES whose ``call``-th ``__getitem__`` runs ``action`` (raise KeyboardInterrupt, send a signal)."""

    def __init__(self, call, action):
        self.calls, self.call, self.action = 0, call, action

    def __len__(self):
        return len(FRAMES)

    def __getitem__(self, i):
        self.calls += 1
        if self.calls == self.call:
            self.action()
        return FRAMES[i]


def _raise_interrupt():
    raise KeyboardInterrupt


def test_interrupt_in_data_saves_that_step_and_resume_is_exact(tmp_path, straight):
    out = tmp_path / "run"
    frames = Interrupting(9, _raise_interrupt)  # 2 frames a step: the 9th read starts step 5
    with pytest.raises(TrainingInterrupted) as info:
        _train(out, frames)
    assert str(info.value) == f"interrupted at step 4; checkpoint saved in {out}; continue with --resume"
    assert isinstance(info.value, KeyboardInterrupt) and info.value.step == 4 and info.value.saved
    assert ckpt.read_state(out)["step"] == 4
    assert [r["step"] for r in ckpt.read_metrics(out)] == [1, 2, 3, 4]
    with open(out / ckpt.METRICS_FILE, "a") as f:
        f.write('{"step": 5, "tot')  # killed while writing a row
    seen_before = straight[1][:8]
    with pytest.warns(UserWarning, match=r"metrics.jsonl: line 5 is incomplete"):
        resumed = _train(out, resume=True)
    _assert_same_run(straight, resumed, out, seen_before)


def test_interrupt_in_forward_pass_restores_batchnorm_and_resume_is_exact(tmp_path, straight, monkeypatch):
    forward, calls = loop.FrameLoss.forward, []

    def interrupted_forward(self, frames):
        calls.append(1)
        losses = forward(self, frames)  # BatchNorm statistics move, then Ctrl-C
        if len(calls) == 3:
            raise KeyboardInterrupt
        return losses

    monkeypatch.setattr(loop.FrameLoss, "forward", interrupted_forward)
    out = tmp_path / "run"
    with pytest.raises(TrainingInterrupted, match="interrupted at step 2; checkpoint saved"):
        _train(out)
    monkeypatch.setattr(loop.FrameLoss, "forward", forward)
    _assert_same_run(straight, _train(out, resume=True), out, straight[1][:4])


@pytest.fixture
def signal_not_ignored(request):
    """The signal as a terminal delivers it: a shell's background job (``cmd &``) starts with SIGINT
    ignored, and then training rightly leaves it alone (see coff.train.loop._StopSignals)."""
    sig = request.node.callspec.params["sig"]
    previous = signal.getsignal(sig)
    if previous is signal.SIG_IGN:
        signal.signal(sig, signal.default_int_handler if sig == signal.SIGINT else signal.SIG_DFL)
    yield
    signal.signal(sig, previous)


@pytest.mark.parametrize("sig, words", [(signal.SIGINT, "interrupted"), (signal.SIGTERM, "stopped by SIGTERM")])
def test_signal_finishes_the_step_then_saves(tmp_path, straight, sig, words, signal_not_ignored):
    out = tmp_path / "run"
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    frames = Interrupting(5, lambda: signal.raise_signal(sig))  # while reading step 3's frames
    with pytest.raises(TrainingInterrupted) as info:
        _train(out, frames)
    assert str(info.value) == f"{words} at step 3; checkpoint saved in {out}; continue with --resume"
    assert ckpt.read_state(out)["step"] == 3
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers  # put back
    if sig == signal.SIGINT:
        _assert_same_run(straight, _train(out, resume=True), out, straight[1][:6])


def test_checkpoint_by_wall_time(tmp_path, monkeypatch):
    clock = iter(range(0, 10_000, 40))  # 40 s per step
    monkeypatch.setattr(loop, "_clock", lambda: next(clock))
    saved, save = [], ckpt.save_checkpoint
    monkeypatch.setattr(ckpt, "save_checkpoint", lambda *a, **k: (saved.append(a[6]), save(*a, **k)))
    cfg = dataclasses.replace(CFG, steps=5, ckpt_minutes=1.0)
    _train(tmp_path / "a", cfg=cfg)
    assert saved == [2, 4, 5]  # >= 60 s after the last one, and the end
    saved.clear()
    _train(tmp_path / "b", cfg=dataclasses.replace(cfg, ckpt_minutes=0))
    assert saved == [5]


def test_metrics_torn_middle_line_is_an_error_last_line_a_warning(tmp_path):
    path = tmp_path / ckpt.METRICS_FILE
    path.write_text('{"step": 1}\n{"step": 2}\n{"st')
    with pytest.warns(UserWarning, match=r"metrics.jsonl: line 3 is incomplete"):
        assert ckpt.read_metrics(tmp_path) == [{"step": 1}, {"step": 2}]
    path.write_text('{"step": 1}\n{"ste\n{"step": 3}\n')
    with pytest.raises(DataError, match=r"metrics.jsonl \[line 2\]: not valid JSON"):
        ckpt.read_metrics(tmp_path)
    with pytest.raises(DataError, match=r"line 2"):
        ckpt.truncate_metrics(tmp_path, 3)


@pytest.mark.parametrize("field, value", [
    ("steps", 0), ("steps", -3), ("epochs", 0), ("batch_size", 0), ("lr", 0.0), ("lr", math.inf), ("lr", math.nan),
    ("ckpt_every", 0), ("ckpt_minutes", -1.0), ("log_every", 0), ("val_every", -1), ("val_frames", -1),
    ("num_workers", -1), ("pct_start", 0.0), ("pct_start", 1.0)])
def test_train_config_rejects_bad_numbers(field, value):
    with pytest.raises(ValueError, match=rf"TrainConfig.{field} must be"):
        TrainConfig(**{field: value})


def test_train_config_yaml_error_names_file_and_field(tmp_path):
    (tmp_path / "c.yaml").write_text("train:\n  ckpt_minutes: -2\n")
    with pytest.raises(DataError, match=r"c.yaml \[train\]: TrainConfig.ckpt_minutes must be"):
        load_config(tmp_path / "c.yaml")
    assert TrainConfig(ckpt_minutes=0, val_every=0, steps=None).ckpt_minutes == 0


# ---------------------------------------------------------------------------------- the command
@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from coff.data.opv2v import write_frame

    root = tmp_path_factory.mktemp("data")
    for frame in FRAMES[:4]:
        write_frame(root, "train", frame)
    config = root / "tiny.yaml"
    save_config(config, MODEL, dataclasses.replace(CFG, steps=None, epochs=1))
    return root, config


def _cli(dataset, out, *extra):
    root, config = dataset
    return main(["train", "--data", str(root), "--config", str(config), "--out", str(out), "--fusion", "ego",
                 "--device", "cpu", "--no-progress", "--steps", "2", *extra])


def _files(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err.strip()


@pytest.mark.parametrize("flag", ["--steps", "--epochs", "--batch-size", "--threads"])
@pytest.mark.parametrize("value", ["0", "-1"])
def test_cli_rejects_non_positive_counts(tmp_path, dataset, capsys, flag, value):
    root, config = dataset
    argv = ["train", "--data", str(root), "--config", str(config), "--out", str(tmp_path / "run"), flag, value]
    assert main(argv) == 2
    assert _one_line(capsys) == f"coff train: error: {flag} must be >= 1, got {value}"
    assert not (tmp_path / "run").exists()


def test_cli_never_trains_over_a_run_without_resume_or_overwrite(tmp_path, dataset, capsys):
    out = tmp_path / "run"
    out.mkdir()  # an empty folder takes a new run
    assert _cli(dataset, out) == 0
    capsys.readouterr()
    (out / "notes.txt").write_text("mine")
    before = _files(out)
    assert _cli(dataset, out) == 2
    line = _one_line(capsys)
    assert f"--out {out} already holds a run (a checkpoint at step 2 and metrics.jsonl with 2 rows)" in line
    assert "--resume" in line and "--overwrite" in line and "another --out" in line
    assert _files(out) == before  # byte for byte, nothing added

    assert _cli(dataset, out, "--overwrite") == 0  # starts again: a fresh curve, the user's file kept
    assert [r["step"] for r in ckpt.read_metrics(out)] == [1, 2]
    assert (out / "notes.txt").read_text() == "mine"
    with pytest.raises(SystemExit) as exit_info:
        _cli(dataset, out, "--overwrite", "--resume")
    assert exit_info.value.code == 2


def test_cli_resume_needs_a_checkpoint(tmp_path, dataset, capsys):
    for out, where in ((tmp_path / "missing", "it does not exist"), (tmp_path, "it is empty")):
        assert _cli(dataset, out, "--resume") == 2
        line = _one_line(capsys)
        assert line.startswith(f"coff train: error: --resume: no checkpoint (state.pt) to continue in {out}")
        assert where in line
    (tmp_path / ckpt.METRICS_FILE).write_text('{"step": 1}\n')  # stopped before its first checkpoint
    assert _cli(dataset, tmp_path, "--resume") == 2
    assert "metrics.jsonl with 1 row); start it again with --overwrite" in _one_line(capsys)


def test_cli_ctrl_c_saves_exits_130_and_resumes(tmp_path, dataset, capsys, monkeypatch):
    forward, calls = loop.FrameLoss.forward, []

    def interrupted_forward(self, frames):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return forward(self, frames)

    monkeypatch.setattr(loop.FrameLoss, "forward", interrupted_forward)
    out = tmp_path / "run"
    assert _cli(dataset, out) == 130
    assert _one_line(capsys) == f"coff train: interrupted at step 1; checkpoint saved in {out}; continue with --resume"
    assert _cli(dataset, out, "--resume") == 0
    assert "trained 2 steps" in capsys.readouterr().out
    assert [json.loads(x)["step"] for x in (out / ckpt.METRICS_FILE).read_text().splitlines()] == [1, 2]


def test_resume_refuses_a_state_from_another_save(tmp_path):
    _train(tmp_path / "a", stop_at=1)
    _train(tmp_path / "b", stop_at=2)
    (tmp_path / "b" / ckpt.STATE_FILE).write_bytes((tmp_path / "a" / ckpt.STATE_FILE).read_bytes())  # torn save
    with pytest.raises(DataError, match=r"state.pt \[weights_sha256\]: belongs to other weights"):
        _train(tmp_path / "b", resume=True)
