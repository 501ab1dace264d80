"""Checkpoints: ``model.safetensors`` + ``config.yaml`` + ``state.pt`` + ``metrics.jsonl`` in one dir.

``model.safetensors`` + ``config.yaml`` alone are loadable by coff.model.detector.load_detector;
``state.pt`` holds what resuming needs (optimiser, scheduler, step, RNG states).
All three files are written to temporary names first and then renamed, so a crash never leaves a
torn file; ``state.pt`` records the weights' sha256 too, so a crash between the renames (weights of
one save, state of another) is refused on resume instead of silently mixing two steps.
``metrics.jsonl`` is appended a row at a time: a torn last row (the process was killed while writing
it) is dropped with a warning when read.
"""
from __future__ import annotations

import dataclasses
import json
import os
import random
import warnings
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file
from torch import nn

from coff.data.errors import DataError
from coff.model.config import ModelConfig, TrainConfig, save_config
from coff.model.weights import CHECKSUM_KEY, load_tensors, read_tensors, recorded_checksum, sha256_of

MODEL_FILE, CONFIG_FILE, STATE_FILE, METRICS_FILE = "model.safetensors", "config.yaml", "state.pt", "metrics.jsonl"


def save_checkpoint(out_dir: Path, model: nn.Module, model_cfg: ModelConfig, train_cfg: TrainConfig,
                    optimizer, scheduler, step: int, extra: dict | None = None, fusion: dict | None = None,
                    rng: dict | None = None) -> None:
    """Write weights, config (with the fusion trained in the loop) and resume state atomically.

    ``rng``: the RNG states to record (default: the current ones).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    model_tmp, config_tmp, state_tmp = (_tmp(out_dir / name) for name in (MODEL_FILE, CONFIG_FILE, STATE_FILE))
    save_file(tensors, str(model_tmp))
    checksum = sha256_of(model_tmp)
    save_config(config_tmp, model_cfg, train_cfg, fusion, (extra or {}).get("fusion"), checksum)
    state = {"step": step, "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
             "rng": rng if rng is not None else rng_state(), "extra": extra or {}, CHECKSUM_KEY: checksum}
    torch.save(state, state_tmp)
    for tmp in (model_tmp, config_tmp, state_tmp):
        _fsync(tmp)
    for tmp, name in ((model_tmp, MODEL_FILE), (config_tmp, CONFIG_FILE), (state_tmp, STATE_FILE)):
        os.replace(tmp, out_dir / name)


def read_state(out_dir: Path) -> dict:
    """``state.pt`` of a run (step, optimiser, scheduler, RNG); a DataError naming it when unreadable."""
    path = Path(out_dir) / STATE_FILE
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint ({STATE_FILE}) in {out_dir}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # pickle / zip errors of a damaged file: many types
        raise DataError(path, None, f"not a readable checkpoint ({type(err).__name__}: {err})") from err
    if not isinstance(state, dict) or not isinstance(state.get("step"), int):
        raise DataError(path, "step", "not a coff training checkpoint")
    return state


def load_checkpoint(out_dir: Path, model: nn.Module, optimizer=None, scheduler=None) -> dict:
    """Restore weights (and optimiser / scheduler / RNG if given); returns the state dict."""
    out_dir = Path(out_dir)
    state = read_state(out_dir)
    expected = state.get(CHECKSUM_KEY)
    if expected is not None and (out_dir / CONFIG_FILE).is_file() and \
            recorded_checksum(out_dir / CONFIG_FILE) != expected:
        raise DataError(out_dir / STATE_FILE, CHECKSUM_KEY,
                        f"belongs to other weights than {out_dir / MODEL_FILE} (the run was stopped while "
                        f"saving its checkpoint); start again with --overwrite, or from the weights with --init")
    device = str(next(model.parameters()).device)
    load_tensors(model, read_tensors(out_dir / MODEL_FILE, out_dir / CONFIG_FILE, device), out_dir / CONFIG_FILE)
    if optimizer is not None:
        optimizer.load_state_dict(state["optimizer"])
    if scheduler is not None:
        scheduler.load_state_dict(state["scheduler"])
    set_rng_state(state["rng"])
    return state


def load_weights(path: str | Path, model: nn.Module) -> bool:
    """Initialise from another run's weights (a checkpoint dir or a .safetensors file).

    Weights without a wire codec may start a model that has one: the codec is left to the caller
    (its PCA start).  Weights without provmax's provenance module (F-Cooper's) may start a model that
    has one: it keeps its start, a zero correction, so the model begins as F-Cooper.  Extractor-split
    weights start a split "block1" model, their RPN's first block moved before fusion (a fresh codec).
    Returns whether the codec still needs its start.
    """
    from coff.model.backbone import block1_split_tensors
    from coff.model.detector import resolve_weights

    file, config = resolve_weights(path)
    if not file.is_file():
        raise FileNotFoundError(f"--init weights not found: {file}")
    tensors = read_tensors(file, config if config.is_file() else None, str(next(model.parameters()).device))
    if model.cfg.split == "block1" and any(k.startswith("rpn.block1.") for k in tensors):
        tensors = block1_split_tensors(tensors)  # extractor-split weights start the later cut
    codec = getattr(model, "codec", None)
    fresh_codec = codec is not None and not any(k.startswith("codec.") for k in tensors)
    if fresh_codec:
        tensors = {**tensors, **{f"codec.{k}": v for k, v in codec.state_dict().items()}}
    provenance = getattr(model, "provenance", None)
    if provenance is not None and not any(k.startswith("provenance.") for k in tensors):
        tensors = {**tensors, **{f"provenance.{k}": v for k, v in provenance.state_dict().items()}}
    load_tensors(model, tensors, file)
    return fresh_codec


def recorded_steps(path: str | Path | None) -> int:
    """Optimiser steps behind some weights: their ``train.total_steps`` (else ``train.steps``), 0 if unknown."""
    if path is None:
        return 0
    from coff.model.detector import resolve_weights

    config = resolve_weights(path)[1]
    if not config.is_file():
        return 0
    recorded = TrainConfig.from_yaml(config)
    return int(recorded.total_steps or recorded.steps or 0)


def with_history(train_cfg: TrainConfig, init: str | Path | None, steps: int) -> TrainConfig:
    """``train_cfg`` with the run's history recorded: ``init`` and the total steps since scratch."""
    name = None if init is None else str(init)
    return dataclasses.replace(train_cfg, init=name, total_steps=recorded_steps(init) + steps)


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
        f.write(json.dumps(row) + "\n")  # one write: a kill tears at most this last line


def read_metrics(out_dir: Path) -> list[dict]:
    """The rows of a run's ``metrics.jsonl`` ([] when it has none).

    A torn last line (the process was killed while writing it) is dropped with a warning naming the
    file and the line; a bad line before the last is a DataError naming them.
    """
    path = Path(out_dir) / METRICS_FILE
    if not path.is_file():
        return []
    numbered = [(n, line) for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1) if line.strip()]
    rows = []
    for k, (n, line) in enumerate(numbered):
        try:
            row = json.loads(line)
        except json.JSONDecodeError as err:
            row, problem = None, f"not valid JSON ({err.msg} at column {err.colno})"
        else:
            problem = None if isinstance(row, dict) else f"expected a JSON object, got {type(row).__name__}"
        if problem is None:
            rows.append(row)
        elif k == len(numbered) - 1:
            warnings.warn(f"{path}: line {n} is incomplete (the run was stopped while writing it); dropped",
                          stacklevel=2)
        else:
            raise DataError(path, f"line {n}", f"{problem}; only the last line may be torn, so the file is damaged")
    return rows


def truncate_metrics(out_dir: Path, step: int) -> None:
    """Drop rows logged after the checkpoint being resumed (and a torn last row), so the curve has no
    duplicates and new rows start on a line of their own."""
    path = Path(out_dir) / METRICS_FILE
    if not path.is_file():
        return
    rows = [r for r in read_metrics(out_dir) if r.get("step", 0) <= step]
    _atomic(path, lambda p: Path(p).write_text("".join(json.dumps(r) + "\n" for r in rows)))


# ------------------------------------------------------------------------- the run folder
RUN_FILES = (MODEL_FILE, CONFIG_FILE, STATE_FILE, METRICS_FILE)  # what --overwrite deletes (+ their .tmp)


def describe_run(out_dir: Path) -> str | None:
    """What of a training run ``out_dir`` holds, in words (None when it holds none of a run's files)."""
    out_dir = Path(out_dir)
    parts = []
    if (out_dir / STATE_FILE).is_file():
        try:
            parts.append(f"a checkpoint at step {read_state(out_dir)['step']}")
        except DataError:
            parts.append(f"an unreadable checkpoint ({STATE_FILE})")
    elif (out_dir / MODEL_FILE).is_file():
        parts.append(f"weights ({MODEL_FILE}) without a resumable state")
    elif (out_dir / CONFIG_FILE).is_file():
        parts.append(CONFIG_FILE)
    if (out_dir / METRICS_FILE).is_file():
        with open(out_dir / METRICS_FILE, errors="replace") as f:
            rows = sum(1 for line in f if line.strip())
        parts.append(f"{METRICS_FILE} with {rows} row{'s' if rows != 1 else ''}")
    return " and ".join(parts) or None


def check_run_dir(out_dir: Path, resume: bool, overwrite: bool) -> None:
    """Refuse, before anything is written, to start a run over another one or to resume nothing.

    A missing or empty folder (or one with none of a run's files) takes a new run; one that holds a
    run needs ``--resume`` (continue it) or ``--overwrite`` (start again, deleting its files).
    """
    out_dir = Path(out_dir)
    if resume and overwrite:
        raise ValueError("--resume and --overwrite exclude each other: continue the run, or start it again")
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out {out_dir} is a file, not a run folder")
    held = describe_run(out_dir) if out_dir.is_dir() else None
    if resume:
        if not (out_dir / STATE_FILE).is_file():
            where = "does not exist" if not out_dir.exists() else (f"holds {held}" if held else "is empty")
            hint = "start it again with --overwrite" if held else "drop --resume to start a new run"
            raise FileNotFoundError(f"--resume: no checkpoint ({STATE_FILE}) to continue in {out_dir} (it {where}); "
                                    f"{hint}")
        return
    if held and not overwrite:
        raise ValueError(f"--out {out_dir} already holds a run ({held}); continue it with --resume, start it "
                         f"again with --overwrite (deletes its {', '.join(RUN_FILES)}), or choose another --out")


def remove_run(out_dir: Path) -> None:
    """Delete a run's files (``--overwrite``); other files in the folder are left alone."""
    for name in RUN_FILES:
        for path in (Path(out_dir) / name, _tmp(Path(out_dir) / name)):
            if path.is_file():
                path.unlink()


def _tmp(path: Path) -> Path:
    return path.with_name(path.name + ".tmp")


def _fsync(path: Path) -> None:
    """Flush a written file to the disk, so the rename that follows never publishes an empty file."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # file systems without fsync
    finally:
        os.close(fd)


def _atomic(path: Path, write) -> None:
    tmp = _tmp(path)
    write(tmp)
    os.replace(tmp, path)
