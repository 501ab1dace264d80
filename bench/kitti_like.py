"""Single-vehicle detectors on KITTI-like simulated street scenes (issue #12's proxy for real KITTI).

Makes (once) a KITTI-format test set per world: HDL-64E at KITTI's 1.73 m, receiver only,
multilane + intersection streets, labels in the camera image (``coff simulate --format kitti``).
Then runs ``coff detect --method ego`` with each weights file and scores it with
``coff eval --predictions`` (BEV IoU 0.5; precision and recall at confidence 0.5, AP over all).
A result is kept in ``--out`` under the name, the world and the weights file's sha256, so the same
bytes are scored once and changed weights are scored again.

    .venv/bin/python bench/kitti_like.py --weights old=ego_v1.safetensors new=coff/weights/ego.safetensors
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from coff.model.weights import sha256_of

COFF = [sys.executable, "-m", "coff.cli"]


def run(args: list[str]) -> None:
    subprocess.run([*COFF, *args], check=True, stdout=subprocess.DEVNULL)


def make_set(root: Path, world: str, scenes: int, frames: int, seed: int) -> Path:
    data = root / f"kitti_like_{world}"
    if not (data / "test" / "velodyne").is_dir():
        for kind in ("multilane", "intersection"):
            run(["simulate", "--format", "kitti", "--world", world, "--scenario", kind, "--lidar", "hdl64",
                 "--senders", "0", "--scenarios", str(scenes), "--frames", str(frames), "--split", "test",
                 "--seed", str(seed), "--out", str(data)])
    return data


def score(data: Path, weights: str, out: Path) -> dict:
    preds, metrics = out / "predictions", out / "eval"
    if not (metrics / "predictions_metrics.json").exists():
        run(["detect", "--data", str(data), "--split", "test", "--format", "kitti", "--method", "ego", "--weights",
             weights, "--out", str(preds), "--overwrite"])
        run(["eval", "--data", str(data), "--split", "test", "--format", "kitti", "--predictions", str(preds),
             "--out", str(metrics), "--bootstrap", "0"])
    result = json.loads((metrics / "predictions_metrics.json").read_text())
    block = result["methods"]["ego"]["all"]["all"]
    return {**block, "frames": result["config"]["frames"]}


def weights_tag(path: str) -> str:
    """The first 12 hex digits of the weights file's sha256: a result is reused only for the same bytes."""
    return sha256_of(path)[:12]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", nargs="+", required=True, metavar="NAME=PATH")
    parser.add_argument("--worlds", nargs="+", default=["realistic", "clean"])
    parser.add_argument("--scenes", type=int, default=8, help="scenes per street layout")
    parser.add_argument("--frames", type=int, default=3)
    parser.add_argument("--seed", type=int, default=9100)
    parser.add_argument("--out", type=Path, default=Path("bench_results/kitti_like"))
    args = parser.parse_args()
    rows = ["| weights | test world | frames | GT cars | AP@0.5 | precision @ 0.5 | recall @ 0.5 | FP / frame |",
            "|---|---|---|---|---|---|---|---|"]
    for world in args.worlds:
        data = make_set(args.out, world, args.scenes, args.frames, args.seed)
        for spec in args.weights:
            name, path = spec.split("=", 1)
            m = score(data, path, args.out / f"{name}_{world}_{weights_tag(path)}")
            rows.append(f"| {name} | {world} | {m['frames']} | {m['gt']} | {100 * m['ap']:.1f} | "
                        f"{100 * (m['precision'] or 0):.1f} | {100 * (m['recall'] or 0):.1f} | "
                        f"{m['fp'] / m['frames']:.2f} |")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
