"""Inference backends of the dense network parts (issue #27): eager torch against exported graphs.

    .venv/bin/python bench/runtime.py --weights fcooper_c32 --threads 2 --repeats 15

For each grid (``front``: the weights' own; ``360``: x in [-70.4, 70.4] m, y in [-40, 40] m, the same
weights, whose anchors follow the grid) and each dense part (``RPN+head``: ``detector.head`` on the
shared map; ``extractor``: ``detector.backbone`` after the pillar scatter, occupancy mask included;
``codec``: the wire codec's compress + restore, when the weights have one), one run times, on the same
inputs (the map and pseudo-image of a seeded synthetic cloud):

* eager torch (the detector as it trains; its convolutions already run channels-last inside);
* torch, channels-last: the whole module and its inputs converted to channels-last memory;
* ``torch.compile`` (inductor), skipped with a note when it does not compile on this CPU (``--no-compile``);
* ONNX Runtime and OpenVINO (f32), OpenVINO in bfloat16 (where the CPU has it), both runtimes on the
  int8 extractor and RPN + head (calibrated on the warm-up calls' one input, so its max abs diff is a
  best case) and
  ``auto`` (each part on the runtime it times faster here; the note names it) through :func:`coff.model.runtime.accelerate`,
  the path ``coff detect`` / ``eval`` / ``node`` take (numpy conversions included).

The table gives the median and p90 over ``--repeats`` calls after ``--warmup`` calls, the speed-up
against eager torch measured in the same run (``x`` = torch median / median), the largest absolute
difference from eager torch's outputs, and the first call's cost (export or load, compilation).
"""
from __future__ import annotations

import argparse
import copy
import os
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from coff.geometry.grid import BEVGrid
from coff.model.detector import load_detector
from coff.model.export import INT8_PARTS, warm_up_calls
from coff.model.runtime import (accelerate, backend_of, bf16_supported, cache_dir, keep_freed_memory, resolve_backend,
                                runtime_available)

GRID_360 = BEVGrid(x_range=(-70.4, 70.4), y_range=(-40.0, 40.0), z_range=(-3.0, 1.0), cell=0.4, stride=2)
RUNTIME_VARIANTS = {"onnxruntime": ("onnxruntime", "fp32"), "openvino": ("openvino", "fp32"),
                    "openvino bf16": ("openvino", "bf16"), "onnxruntime int8": ("onnxruntime", "int8"),
                    "openvino int8": ("openvino", "int8"), "auto": ("auto", "fp32")}  # name -> (backend, precision)
VARIANTS = ("torch", "torch channels-last", "torch.compile", *RUNTIME_VARIANTS)
AUTO_PARTS = {"RPN+head": ("head",), "extractor": ("extractor",), "codec": ("compress", "restore")}


def synthetic_cloud(grid: BEVGrid, points: int, seed: int = 0) -> torch.Tensor:
    """A ground plane over the grid plus car-sized blobs, (N, 4) float32 (what a scan's pillars look like)."""
    rng = np.random.default_rng(seed)
    (x0, x1), (y0, y1) = grid.x_range, grid.y_range
    n_ground = points * 2 // 3
    ground = np.column_stack([rng.uniform(x0, x1, n_ground), rng.uniform(y0, y1, n_ground),
                              rng.normal(-1.8, 0.05, n_ground), rng.uniform(0, 1, n_ground)])
    blobs, per = [], max(1, (points - n_ground) // 40)
    for cx, cy in rng.uniform((x0, y0), (x1, y1), size=(40, 2)):
        blobs.append(np.column_stack([rng.normal(cx, 1.2, per), rng.normal(cy, 0.6, per), rng.uniform(-1.8, -0.3, per),
                                      rng.uniform(0, 1, per)]))
    return torch.from_numpy(np.concatenate([ground, *blobs]).astype(np.float32))


def part_calls(detector) -> dict[str, callable]:
    """Each dense part as a function of its inputs, running whatever ``detector`` has installed."""
    calls = {"RPN+head": lambda fmap, pseudo, occ: detector.head(fmap),
             "extractor": lambda fmap, pseudo, occ: detector.backbone(pseudo, occ)}
    if detector.codec is not None:
        calls["codec"] = lambda fmap, pseudo, occ: detector.codec.restore(detector.codec.compress(fmap))
    return calls


def flat(out) -> list[torch.Tensor]:
    return [out] if isinstance(out, torch.Tensor) else [out.cls, out.reg, out.dir]


def variants(detector, args, cache: Path) -> dict[str, tuple[object, str]]:
    """name -> (detector running it, or None if skipped, note)."""
    out = {"torch": (detector, "")}
    last = copy.deepcopy(detector).to(memory_format=torch.channels_last)
    out["torch channels-last"] = (last, "")
    out["torch.compile"] = (None, "--no-compile") if args.no_compile else (detector, "")
    for name, (backend, precision) in RUNTIME_VARIANTS.items():
        if name not in args.backends:
            out[name] = (None, "not asked (--backends)")
        elif backend != "auto" and runtime_available(backend) is not None:
            out[name] = (None, f"not installed ({runtime_available(backend)})")
        elif precision == "bf16" and not bf16_supported():
            out[name] = (None, "no native bfloat16 on this CPU")
        else:
            det = accelerate(copy.deepcopy(detector), backend, cache=cache, precision=precision)
            out[name] = (det, "") if resolve_backend(backend) != "torch" else (None, "fell back to torch")
    return out


def bench_grid(label: str, detector, args, cache: Path) -> list[dict]:
    """Every (part, variant) of one grid; the variants' calls interleaved, so that load drifts hit all alike."""
    grid = detector.cfg.grid
    cloud = synthetic_cloud(grid, args.points)
    with torch.no_grad():
        pillars = detector.voxelizer([cloud])
        pseudo = detector.encoder(pillars)
        fmap = detector.backbone(pseudo, pillars.occupied)
    inputs = (fmap, pseudo, pillars.occupied)
    inputs_last = tuple(t.contiguous(memory_format=torch.channels_last) if t.ndim == 4 else t for t in inputs)
    shape = f"{label} ({fmap.shape[1]} x {fmap.shape[2]} x {fmap.shape[3]})"
    runners = variants(detector, args, cache)
    rows = []
    for part in [p for p in part_calls(detector) if p in args.parts]:
        calls, part_rows = {}, {}
        for variant in VARIANTS:
            det, note = runners[variant]
            int8 = RUNTIME_VARIANTS.get(variant, ("", ""))[1] == "int8"
            if int8 and not set(AUTO_PARTS[part]) & set(INT8_PARTS):
                det, note = None, "int8 leaves it in fp32"
            row = part_rows[variant] = {"grid": shape, "part": part, "variant": variant, "note": note, "times": []}
            rows.append(row)
            if det is None:
                continue
            call = part_calls(det)[part]
            feed = inputs_last if variant == "torch channels-last" else inputs
            try:
                with warnings.catch_warnings(), torch.no_grad():
                    warnings.simplefilter("ignore")
                    if variant == "torch.compile":
                        call = torch.compile(call, dynamic=False)
                    start = time.perf_counter()
                    out = call(*feed)  # export + load, or compilation
                    row["first"] = (time.perf_counter() - start) * 1e3
                    # int8: the first inputs calibrate the graph (run in eager torch); then it is quantised
                    for _ in range(max(args.warmup, warm_up_calls("int8" if int8 else "fp32")) - 1):
                        out = call(*feed)
            except Exception as err:  # no compiler, an unsupported op, ...
                row["note"] = f"skipped: {type(err).__name__}: {str(err).splitlines()[0][:80]}"
                continue
            calls[variant] = (call, feed)
            row["outputs"] = flat(out)
            if variant == "auto":
                chosen = {n: p.backend for n, p in det._coff_runtime.parts.items() if p.backend}
                row["note"] = "chose " + ", ".join(f"{n}: {b}" for n, b in chosen.items() if n in AUTO_PARTS[part])
        with torch.no_grad():
            for _ in range(args.repeats):
                for variant, (call, feed) in calls.items():
                    start = time.perf_counter()
                    call(*feed)
                    part_rows[variant]["times"].append((time.perf_counter() - start) * 1e3)
        base = part_rows["torch"]
        for row in part_rows.values():
            if row["times"]:
                row["median"] = statistics.median(row["times"])
                row["p90"] = float(np.percentile(row["times"], 90))
                row["ratio"] = base["median"] / row["median"]
                row["diff"] = max(float((a.float() - b.float()).abs().max())
                                  for a, b in zip(row["outputs"], base["outputs"]))
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| grid | part | backend | median ms | p90 ms | x eager torch | max abs diff | first call ms | note |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "median" in r:
            lines.append(f"| {r['grid']} | {r['part']} | {r['variant']} | {r['median']:.1f} | {r['p90']:.1f} | "
                         f"{r.get('ratio', float('nan')):.2f} | {r['diff']:.1e} | {r['first']:.0f} | {r['note']} |")
        else:
            lines.append(f"| {r['grid']} | {r['part']} | {r['variant']} | | | | | | {r['note']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default="fcooper", help="shipped weights name or checkpoint")
    parser.add_argument("--grids", nargs="+", choices=("front", "360"), default=["front", "360"],
                        help="front: the weights' own grid; 360: x in [-70.4, 70.4], y in [-40, 40]")
    parser.add_argument("--parts", nargs="+", choices=("RPN+head", "extractor", "codec"),
                        default=["RPN+head", "extractor", "codec"])
    parser.add_argument("--backends", nargs="+", choices=tuple(RUNTIME_VARIANTS), default=list(RUNTIME_VARIANTS))
    parser.add_argument("--threads", type=int, default=2, help="torch threads (the runtimes use as many)")
    parser.add_argument("--repeats", type=int, default=15, help="timed calls per measure")
    parser.add_argument("--warmup", type=int, default=3, help="untimed calls first (the first one is reported)")
    parser.add_argument("--points", type=int, default=30000, help="points of the synthetic cloud")
    parser.add_argument("--no-compile", action="store_true", help="skip torch.compile (it takes a while to compile)")
    parser.add_argument("--fresh-cache", action="store_true",
                        help="export into a temporary folder (first call = export + load) instead of the cache "
                             f"({cache_dir()})")
    parser.add_argument("--malloc", choices=("tuned", "default"), default="tuned",
                        help="tuned: glibc keeps freed maps for reuse, as every inference command does")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.malloc == "tuned":
        keep_freed_memory()
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) if args.fresh_cache else cache_dir()
        rows = []
        for label in args.grids:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                detector = load_detector(args.weights, grid=GRID_360 if label == "360" else None, backend="torch")
            rows += bench_grid(label, detector, args, cache)
    load = " ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"bench/runtime.py --weights {args.weights} --threads {args.threads} --repeats {args.repeats} "
          f"--malloc {args.malloc} "
          f"(torch {torch.__version__}; load average {load})")
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
