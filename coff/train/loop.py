"""The one training loop: frames -> fused maps -> head -> loss -> AdamW step (+ DDP, resume).

Intermediate fusion is trained end to end: the encoder gets gradients through the warp and the
fusion of coff.fusion.pipeline.fuse_frame.  Everything that decides the result (init, data
order, augmentation) is seeded, so a resumed run ends with the same weights as a straight one.

Checkpoints: every ``ckpt_every`` steps, whenever ``ckpt_minutes`` of wall time passed since the
last one, at the end, and when the run is stopped.  Ctrl-C (SIGINT) or SIGTERM finishes the step
in progress, saves it and raises :class:`TrainingInterrupted` (a KeyboardInterrupt whose message
is the one line to show); a second Ctrl-C stops at once, dropping the unfinished step, and still
saves the last finished one unless the optimiser was in the middle of its update.  A resumed run
continues exactly as if it had not been stopped.  Under DDP the ranks agree each step (one
all-reduce) on whether to save or stop, so they all stop at the same step; rank 0 writes.
"""
from __future__ import annotations

import logging
import math
import os
import random
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from coff.data.types import CoopFrame
from coff.fusion.pipeline import TRAINABLE_METHODS, decode_heads, fuse_frame
from coff.model.config import ModelConfig, TrainConfig
from coff.model.detector import CooperativeDetector
from coff.model.head import HeadOutput
from coff.model.device import resolve_device
from coff.train import checkpoint as ckpt
from coff.data.cache import cached
from coff.train.dataset import (Realism, TrainFrames, collate_frames, epoch_batches, seen_boxes, sender_only_weights,
                                training_boxes)
from coff.train.distributed import DistInfo, barrier, broadcast_buffers, init_from_env

log = logging.getLogger("coff.train.loop")


def fused_map(detector: CooperativeDetector, frame: CoopFrame, fusion: str, fusion_cfg) -> Tensor:
    """(C, H, W) map the head sees for one frame under ``fusion`` (differentiable)."""
    return fuse_frame(detector, frame, fusion, fusion_cfg)


class FrameLoss(nn.Module):
    """Frames -> loss dict; a module so that DDP wraps the whole step (encode, fuse, head).

    ``precision="bf16"`` runs encode, fusion and head under bfloat16 autocast; the head maps are cast
    back to fp32 before the loss, whose focal and smooth-L1 sums lose too much in 8 mantissa bits.
    """

    def __init__(self, detector: CooperativeDetector, fusion: str, fusion_cfg, min_points: int = 1,
                 precision: str = "fp32", sender_only_weight: float = 1.0):
        super().__init__()
        self.detector, self.fusion, self.fusion_cfg, self.min_points = detector, fusion, fusion_cfg, min_points
        self.bf16 = precision == "bf16"
        self.sender_only_weight = sender_only_weight

    def forward(self, frames: list[CoopFrame]) -> dict[str, Tensor]:
        with torch.autocast(self.detector.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            maps = torch.stack([fused_map(self.detector, f, self.fusion, self.fusion_cfg) for f in frames])
            out = self.detector.head(maps)  # (B, C, H, W) maps in, raw head maps out
        out = HeadOutput(out.cls.float(), out.reg.float(), out.dir.float())
        grid = self.detector.cfg.grid
        gt = [torch.from_numpy(training_boxes(f, grid, self.fusion, self.min_points)) for f in frames]
        if self.sender_only_weight == 1.0:
            return self.detector.loss(out, gt)
        weights = [torch.from_numpy(sender_only_weights(f, grid, self.fusion, self.min_points, self.sender_only_weight))
                   for f in frames]
        return self.detector.loss(out, gt, weights)


@dataclass
class TrainResult:
    out_dir: Path
    step: int
    last_loss: float
    seen: list[str] = field(default_factory=list)  # "scenario/timestamp" of the frames this rank trained on
    detector: CooperativeDetector | None = None  # the trained model (this rank's copy)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def default_device() -> torch.device:
    return torch.device(resolve_device("auto"))


def _cpu_has_bf16() -> bool:
    """Whether oneDNN runs bfloat16 natively on this CPU (torch has no public flag for it)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def make_scheduler(optimizer, cfg: TrainConfig, total_steps: int):
    if cfg.schedule == "onecycle":
        return torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=cfg.lr, total_steps=total_steps + 1,
                                                   pct_start=cfg.pct_start, div_factor=10.0,
                                                   final_div_factor=100.0, cycle_momentum=False)
    return torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(total_steps, 1), eta_min=cfg.lr * 0.01)


class TrainingInterrupted(KeyboardInterrupt):
    """Training stopped by Ctrl-C / SIGTERM; ``str(err)`` is the one line to show the user (what
    step it reached, whether and where it was saved, how to continue)."""

    def __init__(self, message: str, step: int | None = None, saved: bool = False):
        super().__init__(message)
        self.step, self.saved = step, saved


_clock = time.monotonic  # wall-time checkpoints (tests replace it)


class _StopSignals:
    """While training: the first SIGINT / SIGTERM asks the loop to stop after the current step; a
    second one raises KeyboardInterrupt at once.  Installed only in the main thread of the main
    process, never over a signal that is ignored (``nohup``)."""

    def __init__(self):
        self.requested: str | None = None  # name of the first signal
        self._previous: dict = {}
        self._pid = os.getpid()

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                if signal.getsignal(sig) is not signal.SIG_IGN:
                    self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def _handle(self, signum, frame):
        if os.getpid() != self._pid:  # a forked DataLoader worker: the main process decides
            return
        name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        if self.requested is not None:
            raise KeyboardInterrupt(name)
        self.requested = name
        try:  # os.write, not print: a print here can collide with the progress bar's own write
            os.write(2, f"\n{name}: saving a checkpoint after this step, then stopping "
                        f"(press Ctrl-C again to stop at once)\n".encode())
        except OSError:
            pass


def _agree(flags: list[bool], info: DistInfo, device: torch.device) -> list[bool]:
    """Under DDP: each flag is true on every rank when it is true on any (one all-reduce)."""
    if not info.enabled:
        return flags
    import torch.distributed as dist

    t = torch.tensor([float(f) for f in flags], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return [bool(v) for v in t.tolist()]


def train(model_cfg: ModelConfig, train_cfg: TrainConfig, train_frames: Sequence[CoopFrame], out_dir: str | Path,
          fusion: str = "ego", fusion_cfg=None, val_frames: Sequence[CoopFrame] | None = None,
          resume: bool = False, init: str | Path | None = None, device: str | torch.device | None = None,
          stop_at: int | None = None, progress: bool = True, rank: int | None = None,
          overwrite: bool = False, frame_cache: str | Path | None = None) -> TrainResult:
    """Train a detector into ``out_dir``; ``stop_at`` ends this call early (the schedule still
    spans the full run), ``resume`` continues from ``out_dir``'s checkpoint, ``overwrite`` deletes
    the run already in ``out_dir`` (without either, a folder holding a run is refused before anything
    is written). ``frame_cache``: a folder where read frames are kept for later runs
    (coff.data.cache). ``rank`` is ignored (spawn_local passes it); the process group comes from the
    environment.  Ctrl-C / SIGTERM: see the module docstring (raises TrainingInterrupted)."""
    if fusion not in TRAINABLE_METHODS:
        raise ValueError(f"--fusion must be one of {TRAINABLE_METHODS}, got {fusion!r}")
    if fusion == "provmax" and model_cfg.provenance_hidden is None:
        raise ValueError("--fusion provmax learns a provenance module: set model.provenance_hidden in the config "
                         "(coff/configs/retrain_360_provmax.yaml)")
    if len(train_frames) == 0:
        raise ValueError("no training frames")
    out_dir = Path(out_dir)
    ckpt.check_run_dir(out_dir, resume, overwrite)  # every rank, before any rank writes (init below waits for all)
    if fusion_cfg is None:
        from coff.fusion.config import FusionConfig
        fusion_cfg = FusionConfig()
    device = torch.device(device) if device is not None else default_device()
    info = init_from_env(device)
    if device.type == "cuda":
        device = torch.device("cuda", info.local_rank)

    if train_cfg.precision == "bf16" and device.type == "cpu" and not _cpu_has_bf16():
        log.warning("train.precision bf16: this CPU has no AVX512-BF16 or AMX, so bfloat16 is emulated and "
                    "slower than fp32; use precision fp32 here")
    seed_everything(train_cfg.seed)
    detector = CooperativeDetector(model_cfg).to(device)
    fresh_codec = detector.codec is not None and not resume
    if init is not None:
        fresh_codec = ckpt.load_weights(init, detector) and not resume
    if fresh_codec:
        fit_codec(detector, train_frames, train_cfg.codec_pca_frames)
    frozen = freeze(detector, train_cfg.freeze)
    objective = FrameLoss(detector, fusion, fusion_cfg, train_cfg.min_points, train_cfg.precision,
                          train_cfg.sender_only_weight)
    step_module: nn.Module = objective
    if info.enabled:
        step_module = nn.parallel.DistributedDataParallel(
            objective, device_ids=[device.index] if device.type == "cuda" else None)
    optimizer = torch.optim.AdamW([p for p in detector.parameters() if p.requires_grad], lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)

    train_frames = cached(train_frames, train_cfg.cache_gb, frame_cache)
    if val_frames:
        val_frames = cached(val_frames, train_cfg.cache_gb, frame_cache)
    data = TrainFrames(train_frames, train_cfg.seed, train_cfg.augment, Realism.of(train_cfg))
    if train_cfg.augment and train_cfg.gt_sampling > 0:
        data.object_bank()  # cut here, once: DataLoader workers fork with it instead of each cutting one
    batches_of = lambda epoch: epoch_batches(len(data), train_cfg.batch_size, train_cfg.seed, epoch,
                                             info.rank, info.world_size)
    steps_per_epoch = len(batches_of(0))
    total = train_cfg.steps or train_cfg.epochs * steps_per_epoch
    train_cfg = ckpt.with_history(train_cfg, init, total)
    scheduler = make_scheduler(optimizer, train_cfg, total)

    step, saved_step = 0, None  # saved_step: the step of the checkpoint on disk (None: none yet)
    if resume:
        state = ckpt.load_checkpoint(out_dir, detector, optimizer, scheduler)
        planned = state["extra"].get("total_steps", total)
        if planned != total:
            raise ValueError(f"--resume: {out_dir} was planned for {planned} steps, not {total}; resume with the "
                             f"same --steps/--epochs, or start a new run from it with --init")
        trained = state["extra"].get("fusion", fusion)
        if trained != fusion:
            raise ValueError(f"--resume: {out_dir} trains --fusion {trained}, not {fusion}; resume with "
                             f"--fusion {trained}, or start a new run from it with --init")
        step = saved_step = state["step"]
        if info.is_main:
            ckpt.truncate_metrics(out_dir, step)
    elif info.is_main:
        if overwrite:
            ckpt.remove_run(out_dir)  # the old run's files, only now that the new one is ready to start
        out_dir.mkdir(parents=True, exist_ok=True)
    end = total if stop_at is None else min(total, stop_at)

    result = TrainResult(out_dir, step, float("nan"))
    show = progress and info.is_main
    bar = tqdm(total=total, initial=step, desc=f"train {fusion}", unit="step", disable=not show,
               dynamic_ncols=True)
    save = lambda: _save(out_dir, detector, model_cfg, train_cfg, optimizer, scheduler, step, info, fusion,
                         total, fusion_cfg)
    started = time.time()
    last_save_time = _clock()
    phase, buffers, rng = "between", None, ckpt.rng_state()  # phase: what an exception would interrupt
    stop = _StopSignals()
    if step == 0 and val_frames and train_cfg.val_every and info.is_main:  # where the curve starts
        validate_into(out_dir, detector, val_frames, step, fusion, fusion_cfg, train_cfg, bar, show)
    try:
        with stop:
            while step < end:
                epoch, skip = divmod(step, steps_per_epoch)
                loader = torch.utils.data.DataLoader(data, batch_sampler=batches_of(epoch)[skip:],
                                                     collate_fn=collate_frames, num_workers=train_cfg.num_workers)
                for frames in loader:
                    # what a hard interrupt in the forward pass must undo: BatchNorm statistics (and RNG)
                    buffers, rng, phase = [b.detach().clone() for b in detector.buffers()], ckpt.rng_state(), "forward"
                    detector.train()
                    for module in frozen:  # their BatchNorm statistics stay as trained
                        module.eval()
                    losses = step_module(frames)
                    if not torch.isfinite(losses["total"]):
                        raise FloatingPointError(f"non-finite loss at step {step} (frames "
                                                 f"{[f'{f.scenario}/{f.timestamp}' for f in frames]})")
                    optimizer.zero_grad(set_to_none=True)
                    losses["total"].backward()
                    grad_norm = torch.nn.utils.clip_grad_norm_(detector.parameters(), train_cfg.grad_clip)
                    phase = "update"
                    optimizer.step()
                    scheduler.step()
                    step += 1
                    phase = "between"
                    result.seen += [f"{f.scenario}/{f.timestamp}" for f in frames]
                    result.last_loss = float(losses["total"].detach())
                    if info.is_main and (step % train_cfg.log_every == 0 or step == end):
                        ckpt.append_metrics(out_dir, {
                            "step": step, "epoch": epoch, "lr": scheduler.get_last_lr()[0],
                            "grad_norm": float(grad_norm), "time_s": round(time.time() - started, 2),
                            **{k: float(v.detach()) for k, v in losses.items()}})
                    if val_frames and train_cfg.val_every and step % train_cfg.val_every == 0 and info.is_main:
                        validate_into(out_dir, detector, val_frames, step, fusion, fusion_cfg, train_cfg, bar, show)
                    now = _clock()
                    late = bool(train_cfg.ckpt_minutes) and now - last_save_time >= 60 * train_cfg.ckpt_minutes
                    late, stopping = _agree([late, stop.requested is not None], info, device)
                    if step < end and (step % train_cfg.ckpt_every == 0 or late or stopping):
                        save()
                        saved_step, last_save_time = step, now
                    bar.set_postfix(loss=f"{result.last_loss:.3f}", cls=f"{float(losses['cls']):.3f}",
                                    reg=f"{float(losses['reg']):.3f}",
                                    **({} if saved_step is None else {"ckpt": saved_step}), refresh=False)
                    bar.update(1)
                    if stopping and step < end:
                        raise TrainingInterrupted(
                            f"{_stopped_by(stop.requested)} at step {step}; checkpoint saved in {out_dir}; "
                            f"continue with --resume", step, saved=True)
                    if step >= end:
                        break
            bar.close()
            save()  # a signal now changes nothing: the run is complete once this is written
    except TrainingInterrupted:
        raise
    except KeyboardInterrupt:
        bar.close()
        raise _hard_stop(phase, step, saved_step, buffers, rng, detector, out_dir, info, model_cfg, train_cfg,
                         optimizer, scheduler, fusion, total, fusion_cfg) from None
    finally:
        bar.close()
    result.step, result.detector = step, detector
    return result


def freeze(detector: CooperativeDetector, names: Sequence[str]) -> list[nn.Module]:
    """Keep the named top-level modules fixed (no gradient; eval mode in every step); returns them."""
    modules = dict(detector.named_children())
    unknown = [n for n in names if n not in modules or modules[n] is None]
    if unknown:
        raise ValueError(f"train.freeze: no detector module {unknown} (modules: {sorted(n for n, m in modules.items() if m is not None)})")
    for name in names:
        modules[name].requires_grad_(False)
    return [modules[n] for n in names]


@torch.no_grad()
def fit_codec(detector: CooperativeDetector, frames: Sequence[CoopFrame], n_frames: int) -> float:
    """PCA start of a fresh wire codec, on the maps of every agent of ``n_frames`` evenly spaced frames."""
    picks = np.linspace(0, len(frames) - 1, min(n_frames, len(frames))).astype(int)
    was_training = detector.training
    detector.eval()
    maps = torch.cat([detector.encode_batch([np.ascontiguousarray(a.points, dtype=np.float32) for a in frames[int(i)].agents])
                      for i in picks])  # (N_agents, C, H, W)
    detector.train(was_training)
    kept = detector.codec.fit_pca(maps)
    log.info("codec PCA start on %d maps: %d of %d channels keep %.1f %% of the variance", len(maps),
             detector.codec.wire_channels, detector.codec.channels, 100 * kept)
    return kept


def validate_into(out_dir: Path, detector, val_frames, step: int, fusion: str, fusion_cfg, train_cfg: TrainConfig,
                  bar, show: bool) -> None:
    """Validate on the first ``train_cfg.val_frames`` frames and append the row to metrics.jsonl."""
    subset = [val_frames[i] for i in range(min(train_cfg.val_frames, len(val_frames)))]
    row = validate(detector, subset, fusion, fusion_cfg, train_cfg.min_points, progress=show)
    ckpt.append_metrics(out_dir, _finite({"step": step, **row}))
    if show:
        bar.write(f"step {step}: " + ", ".join(f"{k} {v:.4f}" for k, v in row.items()))


def _stopped_by(signal_name: str | None) -> str:
    return "interrupted" if signal_name in (None, "Ctrl-C") else f"stopped by {signal_name}"


def _hard_stop(phase, step, saved_step, buffers, rng, detector, out_dir, info: DistInfo, model_cfg, train_cfg,
               optimizer, scheduler, fusion, total, fusion_cfg) -> TrainingInterrupted:
    """A KeyboardInterrupt inside a step (second Ctrl-C, or raised by the data): save the last
    finished step if the model still holds it, and say what was kept."""
    kept = (f"the checkpoint in {out_dir} (step {saved_step}) is kept; continue with --resume"
            if saved_step is not None else "nothing was saved")
    if phase == "update":  # parameters and optimiser half-way between two steps: not a state to save
        return TrainingInterrupted(f"interrupted at step {step} during the optimiser update; {kept}", step)
    if step == 0 or step == saved_step:
        done = "before the first step" if step == 0 and saved_step is None else f"at step {step}"
        return TrainingInterrupted(f"interrupted {done}; {kept}", step, saved_step is not None)
    if phase == "forward":  # the unfinished forward pass moved the BatchNorm statistics: put them back
        with torch.no_grad():
            for b, saved in zip(detector.buffers(), buffers):
                b.copy_(saved)
    if info.is_main:  # no collectives here: the other ranks may be anywhere
        ckpt.save_checkpoint(out_dir, detector, model_cfg, train_cfg, optimizer, scheduler, step,
                             extra={"fusion": fusion, "world_size": info.world_size, "total_steps": total},
                             fusion=fusion_cfg.to_dict(), rng=rng if phase == "forward" else None)
    return TrainingInterrupted(f"interrupted at step {step}; checkpoint saved in {out_dir}; continue with --resume",
                               step, saved=True)


def _finite(row: dict) -> dict:
    """JSON has no NaN: undefined metrics are written as null."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in row.items()}


def _save(out_dir, detector, model_cfg, train_cfg, optimizer, scheduler, step, info: DistInfo, fusion,
          total: int, fusion_cfg) -> None:
    broadcast_buffers(detector)  # BatchNorm stats of rank 0 everywhere: every rank's model is the same
    if info.is_main:
        ckpt.save_checkpoint(out_dir, detector, model_cfg, train_cfg, optimizer, scheduler, step,
                             extra={"fusion": fusion, "world_size": info.world_size, "total_steps": total},
                             fusion=fusion_cfg.to_dict())
    barrier()


@torch.no_grad()
def validate(detector: CooperativeDetector, frames: Sequence[CoopFrame], fusion: str, fusion_cfg,
             min_points: int = 1, score_threshold: float = 0.5, iou: float = 0.5,
             progress: bool = False) -> dict[str, float]:
    """Mean validation loss and AP@``iou`` (BEV) of the detector under ``fusion``.

    Every method is scored against the same GT, the boxes seen by any agent (the cooperative rule,
    ego included), so the curves of different methods compare.  ``val_ap50`` is the all-point AP
    of coff.eval.metrics; ``val_precision50`` / ``val_recall50`` are taken at ``score_threshold``.
    """
    from coff.eval.metrics import FrameEval, evaluate  # a sibling stage: train scores as eval does

    was_training = detector.training
    detector.eval()
    losses, scored = [], []
    for frame in tqdm(frames, desc="validate", unit="frame", leave=False, disable=not progress):
        gt = seen_boxes(frame, detector.cfg.grid, min_points)  # the cooperative rule, for every method
        out = detector.head(fused_map(detector, frame, fusion, fusion_cfg)[None])
        losses.append(float(detector.loss(out, [torch.from_numpy(gt)])["total"]))
        det = decode_heads(detector, out, fusion_cfg, 0.1)[0]
        scored.append(FrameEval.from_detections(det, gt))
    detector.train(was_training)
    summary = evaluate(scored, iou_threshold=iou, score_threshold=score_threshold)["all"] if scored else {}
    return {"val_loss": float(np.mean(losses)) if losses else math.nan,
            "val_ap50": summary.get("ap", math.nan), "val_precision50": summary.get("precision", math.nan),
            "val_recall50": summary.get("recall", math.nan)}
