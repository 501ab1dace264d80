"""``coff detect``: run one fusion method over a dataset split and write per-frame predictions."""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from tqdm import tqdm

from coff.data.datasets import add_dataset_arguments, dataset_from_args
from coff.fusion.config import FusionConfig
from coff.fusion.pipeline import METHOD_WEIGHTS, METHODS, OPTIONAL_METHODS, CooperativeInference, trained_alignment
from coff.model.detector import resolve_weights
from coff.model.runtime import add_backend_argument

# The detections coff eval caches and computes AP over (EvalConfig.cache_score_threshold, kept equal by a test).
CACHE_SCORE_THRESHOLD = 0.05


def add_commands(subparsers) -> None:
    """Register ``coff detect``."""
    p = subparsers.add_parser("detect", help="cooperative detection over a dataset split -> per-frame JSON",
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", required=True, type=Path, help="dataset root (OPV2V layout, V2V4Real, V2XSet or KITTI)")
    p.add_argument("--split", default="test")
    p.add_argument("--method", default="coff", choices=METHODS + OPTIONAL_METHODS)
    p.add_argument("--weights", help="shipped weights name, checkpoint dir or .safetensors "
                                      "(default: the method's own shipped weights, coff/weights/<method>; late: ego)")
    p.add_argument("--scenario", default=None, help="only this scenario (default: all)")
    p.add_argument("--out", required=True, type=Path, help="folder for <scenario>/<timestamp>.json")
    p.add_argument("--overwrite", action="store_true", help="replace prediction files already in --out")
    p.add_argument("--fusion-config", type=Path, default=None, help="FusionConfig YAML (default constants)")
    p.add_argument("--align", choices=("features", "points"),
                   help="sender alignment (default: the one the weights were trained with)")
    p.add_argument("--score-threshold", type=float, default=CACHE_SCORE_THRESHOLD,
                   help="keep detections above this score (default: the one coff eval computes AP over)")
    add_dataset_arguments(p)
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    add_backend_argument(p)
    p.set_defaults(func=run_detect)


def prediction_record(frame, detections, infos, method: str, model_id: str, grid, score_threshold: float) -> dict:
    """The JSON written per frame (documented in docs/fusion.md); ``coff eval --predictions`` reads it."""
    from coff.fusion.prediction_file import grid_record

    return {"frame": {"scenario": frame.scenario, "timestamp": frame.timestamp,
                      "receiver": int(frame.receiver.cav_id)},
            "method": method, "model_id": model_id, "grid": grid_record(grid), "score_threshold": score_threshold,
            **detections.to_json(), "fusion": [info.to_json() for info in infos]}


def run_detect(args) -> int:
    """Detect every frame of the split (or one scenario) and write one JSON per frame."""
    weights = args.weights or METHOD_WEIGHTS[args.method]
    if args.method in OPTIONAL_METHODS and args.weights is None and not resolve_weights(weights)[0].is_file():
        raise ValueError(f"--method {args.method} ships no weights: give --weights, a run trained with it "
                         f"(coff train --fusion {args.method}; docs/training.md)")
    cfg = FusionConfig.from_yaml(args.fusion_config) if args.fusion_config else FusionConfig()
    cfg = dataclasses.replace(cfg, align=args.align or trained_alignment(weights))
    dataset = dataset_from_args(args, args.data, args.split)
    scenarios = [args.scenario] if args.scenario else dataset.scenarios()
    if args.scenario and args.scenario not in dataset.scenarios():
        raise ValueError(f"scenario {args.scenario!r} not in {args.data}/{args.split}: {dataset.scenarios()}")
    infer = CooperativeInference.from_weights(weights, cfg, args.device, args.score_threshold, backend=args.backend)
    jobs = [(s, t) for s in scenarios for t in dataset.timestamps(s)]
    if not jobs:
        raise FileNotFoundError(f"no frames to detect in {dataset.split_dir}")
    existing = [args.out / s / f"{t}.json" for s, t in jobs if (args.out / s / f"{t}.json").exists()]
    if existing and not args.overwrite:
        raise ValueError(f"{len(existing)} of the {len(jobs)} prediction files exist already in {args.out} "
                         f"(first: {existing[0]}); pass --overwrite to replace them, or choose another --out")
    if args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out {args.out} is a file, expected a folder")
    for scenario, timestamp in tqdm(jobs, desc=f"detect {args.method}", unit="frame"):
        frame = dataset.frame(scenario, timestamp)
        detections, infos = infer.with_info(frame, args.method)
        path = args.out / scenario / f"{timestamp}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(prediction_record(frame, detections, infos, args.method, infer.detector.model_id,
                                                     infer.detector.cfg.grid, args.score_threshold)))
    print(f"wrote {len(jobs)} prediction files to {args.out}")
    return 0
