"""Checkpoints: ``model.safetensors`` + ``config.yaml`` + ``state.pt`` + ``metrics.jsonl`` in one dir.

``model.safetensors`` + ``config.yaml`` alone are loadable by coff.model.detector.load_detector;
``state.pt`` holds what resuming needs (optimiser, scheduler, step, RNG states).
Files are written to a temporary name and renamed, so a crash never leaves a torn checkpoint.
"""
from __future__ import annotations

import json
import os
import random
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from coff.model.config import ModelConfig, TrainConfig, save_config

MODEL_FILE, CONFIG_FILE, STATE_FILE, METRICS_FILE = "model.safetensors", "config.yaml", "state.pt", "metrics.jsonl"


def save_checkpoint(out_dir: Path, model: nn.Module, model_cfg: ModelConfig, train_cfg: TrainConfig,
                    optimizer, scheduler, step: int, extra: dict | None = None, fusion: dict | None = None) -> None:
    """Write weights, config (with the fusion trained in the loop) and resume state atomically."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    _atomic(out_dir / MODEL_FILE, lambda p: save_file(tensors, str(p)))
    method = (extra or {}).get("fusion")
    _atomic(out_dir / CONFIG_FILE, lambda p: save_config(p, model_cfg, train_cfg, fusion, method))
    state = {"step": step, "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
             "rng": rng_state(), "extra": extra or {}}
    _atomic(out_dir / STATE_FILE, lambda p: torch.save(state, p))


def load_checkpoint(out_dir: Path, model: nn.Module, optimizer=None, scheduler=None) -> dict:
    """Restore weights (and optimiser / scheduler / RNG if given); returns the state dict."""
    out_dir = Path(out_dir)
    model.load_state_dict(load_file(str(out_dir / MODEL_FILE), device=str(next(model.parameters()).device)))
    state = torch.load(out_dir / STATE_FILE, map_location="cpu", weights_only=False)
    if optimizer is not None:
        optimizer.load_state_dict(state["optimizer"])
    if scheduler is not None:
        scheduler.load_state_dict(state["scheduler"])
    set_rng_state(state["rng"])
    return state


def load_weights(path: str | Path, model: nn.Module) -> None:
    """Initialise from another run's weights (a checkpoint dir or a .safetensors file)."""
    path = Path(path)
    file = path / MODEL_FILE if path.is_dir() else path
    if not file.is_file():
        raise FileNotFoundError(f"--init weights not found: {file}")
    model.load_state_dict(load_file(str(file), device=str(next(model.parameters()).device)))


def rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []}


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def append_metrics(out_dir: Path, row: dict) -> None:
    with open(Path(out_dir) / METRICS_FILE, "a") as f:
        f.write(json.dumps(row) + "\n")


def read_metrics(out_dir: Path) -> list[dict]:
    path = Path(out_dir) / METRICS_FILE
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def truncate_metrics(out_dir: Path, step: int) -> None:
    """Drop rows logged after the checkpoint being resumed, so the curve has no duplicates."""
    rows = [r for r in read_metrics(out_dir) if r.get("step", 0) <= step]
    path = Path(out_dir) / METRICS_FILE
    _atomic(path, lambda p: Path(p).write_text("".join(json.dumps(r) + "\n" for r in rows)))


def _atomic(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)
