"""Training loop: loss goes down, checkpoints load, and resume loses nothing."""
import dataclasses
import json

import torch
import yaml

from coff.model.config import TrainConfig
from coff.model.detector import load_detector
from coff.train import checkpoint as ckpt
from coff.data.cache import cached
from coff.train.loop import train
from coff.train.synthetic import synthetic_frames, tiny_model_config


FRAMES = synthetic_frames(6, seed=7, points_per_box=150, ground_points=1500)
CFG = TrainConfig(batch_size=2, steps=6, lr=2e-3, ckpt_every=2, log_every=1, val_every=3, val_frames=2, seed=3)


def test_straight_run_equals_half_run_plus_resume(tmp_path):
    model_cfg = tiny_model_config()
    straight = train(model_cfg, CFG, FRAMES, tmp_path / "a", fusion="fcooper", val_frames=FRAMES[:2],
                     device="cpu", progress=False)
    first = train(model_cfg, CFG, FRAMES, tmp_path / "b", fusion="fcooper", val_frames=FRAMES[:2],
                  device="cpu", progress=False, stop_at=3)
    assert first.step == 3
    ckpt.append_metrics(tmp_path / "b", {"step": 5, "total": 123.0})  # logged after the checkpoint, then "crash"
    resumed = train(model_cfg, CFG, FRAMES, tmp_path / "b", fusion="fcooper", val_frames=FRAMES[:2],
                    device="cpu", progress=False, resume=True)
    assert resumed.step == 6 and straight.step == 6
    a, b = straight.detector.state_dict(), resumed.detector.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    assert first.seen + resumed.seen == straight.seen  # same frames in the same order

    rows = ckpt.read_metrics(tmp_path / "b")
    train_steps = [r["step"] for r in rows if "total" in r]
    assert train_steps == [1, 2, 3, 4, 5, 6]  # the stale step-5 row was dropped on resume
    assert [r["step"] for r in rows if "val_loss" in r] == [0, 3, 6]  # step 0: where the curve starts
    assert all("val_ap50" in r for r in rows if "val_loss" in r)
    for name in (ckpt.MODEL_FILE, ckpt.CONFIG_FILE, ckpt.STATE_FILE, ckpt.METRICS_FILE):
        assert (tmp_path / "b" / name).is_file()
    loaded = load_detector(tmp_path / "b")
    for key, value in loaded.state_dict().items():
        assert torch.equal(value, b[key])


def test_loss_decreases_and_init_from_other_weights(tmp_path):
    model_cfg = tiny_model_config()
    cfg = dataclasses.replace(CFG, steps=30, val_every=0, log_every=1, ckpt_every=100, augment=False)
    run = train(model_cfg, cfg, FRAMES, tmp_path / "ego", fusion="ego", device="cpu", progress=False)
    rows = [r for r in ckpt.read_metrics(tmp_path / "ego") if "total" in r]
    early = sum(r["total"] for r in rows[:5]) / 5
    late = sum(r["total"] for r in rows[-5:]) / 5
    assert late < 0.7 * early
    # --init: a fine-tune starts from the given weights, not from a fresh initialisation
    tuned = train(model_cfg, dataclasses.replace(cfg, steps=1, lr=1e-9), FRAMES, tmp_path / "ft",
                  fusion="fcooper", init=tmp_path / "ego", device="cpu", progress=False)
    w0, w1 = run.detector.state_dict(), tuned.detector.state_dict()
    assert torch.allclose(w0["anchor_head.conv_cls.weight"], w1["anchor_head.conv_cls.weight"], atol=1e-6)
    assert json.loads((tmp_path / "ft" / ckpt.METRICS_FILE).read_text().splitlines()[0])["step"] == 1
    # the history is recorded: what the run started from and its steps counted from scratch (30 + 1)
    recorded = yaml.safe_load((tmp_path / "ft" / ckpt.CONFIG_FILE).read_text())["train"]
    assert recorded["init"] == str(tmp_path / "ego") and recorded["total_steps"] == 31
    assert yaml.safe_load((tmp_path / "ego" / ckpt.CONFIG_FILE).read_text())["train"]["total_steps"] == 30
    assert ckpt.recorded_steps(tmp_path / "ft") == 31


def test_frame_cache_serves_the_frames_read_and_keeps_to_its_budget():
    reads = []

    class Counting(list):
        def __getitem__(self, i):
            reads.append(i)
            return list.__getitem__(self, i)

    frames = Counting(FRAMES)
    one = sum(a.points.nbytes for a in FRAMES[0].agents)
    cache = cached(frames, max_gb=2.5 * one / 1e9)  # room for two frames of this size
    assert [cache[i] is FRAMES[i] for i in (0, 1, 0, 1)] == [True] * 4 and reads == [0, 1]
    cache[2], cache[2]
    assert reads.count(2) == 2 and cache.held <= cache.budget  # over budget: read every time
    assert cached(frames, 0) is frames
