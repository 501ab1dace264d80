"""Why feature fusion trailed late fusion: one row per hypothesis, every method on one detector.

    .venv/bin/python bench/ablation.py --data report/data --split test \\
        --rows baseline=maxout_features:features nearest=maxout_features:features:nearest \\
               more_steps=RUN:features points=fcooper:points

Each row is LABEL=WEIGHTS:ALIGN[:RESAMPLE]; every method runs on that one detector (the paper
protocol) and the table prints AP@0.5 (BEV, all ranges) with its 95 % bootstrap interval.
"""
from __future__ import annotations

import argparse

import torch

from coff.data.opv2v import OPV2VDataset
from coff.eval import experiments as ex
from coff.fusion.config import FusionConfig
from coff.model.detector import load_detector

METHODS = ("ego", "late", "early", "fcooper", "coff_noenh", "coff")


def row(weights: str, align: str, resample: str, frames: list, cfg: ex.EvalConfig) -> dict:
    fusion = FusionConfig(align=align, resample=resample)
    run = ex.run_experiments(ex.paper_weights(load_detector(weights), align=align), frames, fusion, cfg, progress=False)
    return ex.summarize(run, cfg, fusion)["methods"]


def cell(block: dict) -> str:
    ci = block["ap_ci95"]
    return f"{100 * block['ap']:.1f} [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]" if ci else f"{100 * block['ap']:.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--rows", nargs="+", required=True, help="LABEL=WEIGHTS:ALIGN[:RESAMPLE]")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    dataset = OPV2VDataset(args.data, args.split)
    frames = [dataset[i] for i in range(len(dataset))]
    cfg = ex.EvalConfig(sensitivity=False, senders_study=False)
    print(f"{len(frames)} frames of {args.data}/{args.split}; AP@0.5 (BEV, all ranges) [95 % interval]\n")
    print("| row | weights | align | " + " | ".join(METHODS) + " | F-Cooper by scenario (multilane / intersection / parking) |")
    print("|---|---|---|" + "---|" * (len(METHODS) + 1))
    for spec in args.rows:
        label, rest = spec.split("=", 1)
        weights, align, *more = rest.split(":")
        methods = row(weights, align, more[0] if more else "bilinear", frames, cfg)
        per_kind = " / ".join(f"{100 * methods['fcooper'][k]['all']['ap']:.1f}" for k in ex.KINDS)
        print(f"| {label} | {weights} | {align}{':' + more[0] if more else ''} | "
              + " | ".join(cell(methods[m]["all"]["all"]) for m in METHODS) + f" | {per_kind} |", flush=True)


if __name__ == "__main__":
    main()
