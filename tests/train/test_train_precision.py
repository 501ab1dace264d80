"""train.precision bf16: the forward pass in bfloat16, the loss, gradients and weights in fp32."""
import dataclasses

import pytest
import torch
import yaml

from coff.fusion.config import FusionConfig
from coff.model.config import TrainConfig
from coff.model.detector import CooperativeDetector
from coff.train import checkpoint as ckpt
from coff.train.loop import FrameLoss, train
from coff.train.synthetic import synthetic_frames, tiny_model_config

FRAMES = synthetic_frames(4, seed=11, points_per_box=150, ground_points=1500)


def _loss_and_grads(precision: str):
    torch.manual_seed(0)
    detector = CooperativeDetector(tiny_model_config())
    losses = FrameLoss(detector, "fcooper", FusionConfig(align="features"), precision=precision)(FRAMES[:2])
    losses["total"].backward()
    return losses, {n: p.grad for n, p in detector.named_parameters() if p.grad is not None}, detector


def test_bf16_loss_and_gradients_are_fp32_and_match_fp32_to_bfloat16_precision():
    exact, exact_grads, _ = _loss_and_grads("fp32")
    half, half_grads, detector = _loss_and_grads("bf16")
    assert half["total"].dtype == torch.float32
    # bfloat16 keeps 8 mantissa bits (relative step 2^-8 ~ 0.4 %): the loss moves by about that, not more
    assert half["total"].item() == pytest.approx(exact["total"].item(), rel=0.03)
    assert half["total"].item() != exact["total"].item()  # the autocast really ran (else this is fp32 twice)
    assert half_grads.keys() == exact_grads.keys()
    for name, grad in half_grads.items():
        assert grad.dtype == torch.float32, name
        assert torch.isfinite(grad).all(), name
    assert all(p.dtype == torch.float32 for p in detector.parameters())
    # the gradient that matters, the whole step's direction, agrees with fp32's
    flat = lambda grads: torch.cat([g.flatten() for g in grads.values()])
    cosine = torch.nn.functional.cosine_similarity(flat(half_grads), flat(exact_grads), dim=0)
    assert cosine > 0.98


def test_bf16_run_trains_and_records_its_precision(tmp_path):
    cfg = TrainConfig(batch_size=2, steps=20, lr=2e-3, ckpt_every=100, log_every=1, val_every=0, seed=3,
                      augment=False, precision="bf16")
    train(tiny_model_config(), cfg, FRAMES, tmp_path / "run", fusion="fcooper", device="cpu", progress=False)
    rows = [r for r in ckpt.read_metrics(tmp_path / "run") if "total" in r]
    assert sum(r["total"] for r in rows[-4:]) < 0.8 * sum(r["total"] for r in rows[:4])
    recorded = yaml.safe_load((tmp_path / "run" / ckpt.CONFIG_FILE).read_text())["train"]
    assert recorded["precision"] == "bf16"


def test_unknown_precision_is_refused():
    with pytest.raises(ValueError, match="precision"):
        TrainConfig(precision="fp16")
    assert dataclasses.replace(TrainConfig(), precision="bf16").precision == "bf16"
