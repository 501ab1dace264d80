"""``coff train``: parse arguments, build the datasets, call coff.train.loop.train."""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import yaml

from coff.data.datasets import add_dataset_arguments, dataset_from_args
from coff.model.config import DEFAULT_CONFIG_PATH, TRAIN_PRECISIONS


def add_commands(subparsers) -> None:
    p = subparsers.add_parser("train", help="train the detector (ego / early / intermediate fusion)",
                              description="Train a detector on an OPV2V-layout dataset. Single process, "
                                          "or DDP with: torchrun --nproc_per_node N -m coff.cli train ...")
    p.add_argument("--data", required=True, type=Path,
                   help="dataset root with train/ and validate/ (OPV2V layout, V2V4Real, V2XSet; KITTI training/)")
    p.add_argument("--fusion", default="fcooper",
                   choices=("ego", "early", "fcooper", "coff", "coff_noenh", "attfuse", "provmax"),
                   help="map the head is trained on (default fcooper = maxout)")
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG_PATH,
                   help="YAML with model:, train: and optional fusion: sections")
    p.add_argument("--out", required=True, type=Path,
                   help="run directory (checkpoint + metrics.jsonl); one that holds a run needs --resume or "
                        "--overwrite")
    again = p.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true",
                       help="continue from the checkpoint in --out (written every train.ckpt_every steps, every "
                            "train.ckpt_minutes of wall time, and on Ctrl-C)")
    again.add_argument("--overwrite", action="store_true",
                       help="start again in an --out that holds a run, deleting that run's checkpoint and "
                            "metrics.jsonl (other files in the folder are kept)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--epochs", type=int, help="override train.epochs")
    group.add_argument("--steps", type=int, help="total optimiser steps (overrides epochs)")
    p.add_argument("--align", choices=("features", "points"),
                   help="how senders reach the receiver grid in the loop (overrides fusion.align; docs/fusion.md)")
    p.add_argument("--init", type=Path, help="start from these weights (checkpoint dir or .safetensors)")
    p.add_argument("--split", default="train", help="training split (default train)")
    p.add_argument("--val-split", default="validate", help="validation split; skipped if absent")
    p.add_argument("--batch-size", type=int, help="override train.batch_size")
    p.add_argument("--device", help="cpu / cuda (default: cuda if available)")
    p.add_argument("--threads", type=int, help="torch CPU threads (1 is faster on an oversubscribed CPU)")
    p.add_argument("--precision", choices=TRAIN_PRECISIONS,
                   help="override train.precision: bf16 runs the forward pass under bfloat16 autocast (faster on "
                        "a CPU with AVX512-BF16 or AMX, and on CUDA; docs/training.md)")
    p.add_argument("--frame-cache", type=Path,
                   help="folder where frames, once read, are kept as pickles for later epochs and runs (shared "
                        "by runs side by side; never inside --data; delete it to free the space)")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    add_dataset_arguments(p)
    p.set_defaults(func=run_train)


def check_flags(args: argparse.Namespace) -> None:
    """The numeric flags of ``coff train``, checked before anything is read or written."""
    for flag, value in (("--steps", args.steps), ("--epochs", args.epochs), ("--batch-size", args.batch_size),
                        ("--threads", args.threads)):
        if value is not None and value < 1:
            raise ValueError(f"{flag} must be >= 1, got {value}")


def run_train(args: argparse.Namespace) -> int:
    """Load the configs and the data, then train.

    Ctrl-C / SIGTERM while training: the loop saves a checkpoint and raises
    coff.train.loop.TrainingInterrupted (a KeyboardInterrupt whose message says the step and how to
    continue); coff.cli.main prints it as one line and exits 130.
    """
    from coff.fusion.config import FusionConfig
    from coff.model.device import resolve_device
    from coff.model.config import load_config
    from coff.train.checkpoint import check_run_dir
    from coff.train.loop import train

    check_flags(args)
    check_run_dir(args.out, args.resume, args.overwrite)  # before the data is read: fail in a second, not a minute
    if args.threads:
        import torch
        torch.set_num_threads(args.threads)
    model_cfg, train_cfg = load_config(args.config)
    overrides = {k: v for k, v in {"epochs": args.epochs, "steps": args.steps,
                                   "batch_size": args.batch_size, "precision": args.precision}.items()
                 if v is not None}
    if args.epochs is not None:
        overrides["steps"] = None
    train_cfg = dataclasses.replace(train_cfg, **overrides)
    fusion_section = (yaml.safe_load(Path(args.config).read_text()) or {}).get("fusion") or {}
    if args.align:
        fusion_section = {**fusion_section, "align": args.align}
    fusion_cfg = FusionConfig.from_dict(fusion_section, str(args.config))

    if args.frame_cache is not None and args.data.resolve() in (args.frame_cache.resolve(), *args.frame_cache.resolve().parents):
        raise ValueError(f"--frame-cache {args.frame_cache} lies inside --data {args.data}: choose a folder outside "
                         f"the dataset")
    if not (args.data / args.split).is_dir():
        raise FileNotFoundError(f"no {args.split}/ split under {args.data}")
    frames = dataset_from_args(args, args.data, args.split, max_senders=train_cfg.max_senders)
    val = dataset_from_args(args, args.data, args.val_split) if (args.data / args.val_split).is_dir() else None
    result = train(model_cfg, train_cfg, frames, args.out, fusion=args.fusion, fusion_cfg=fusion_cfg,
                   val_frames=val, resume=args.resume, init=args.init, device=resolve_device(args.device),
                   progress=not args.no_progress, overwrite=args.overwrite, frame_cache=args.frame_cache)
    if result.last_loss != result.last_loss:  # NaN: no step ran (a resumed run that was complete)
        print(f"{result.out_dir} is already at step {result.step}: nothing left to train")
    else:
        print(f"trained {result.step} steps (last loss {result.last_loss:.4f}) -> {result.out_dir}")
    return 0
