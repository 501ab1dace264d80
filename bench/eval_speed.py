"""`coff eval` wall time (issue #27): the code before the inference runtime against the working tree, in one run.

After ``make demo`` (which makes .venv), on an idle machine; the data is the 81 held-out frames of
docs/results.md (``data/heldout``, the paper's three scenarios x 1-3 senders)::

    COFF=.venv/bin/coff scripts/heldout_data.sh data/heldout
    .venv/bin/python bench/eval_speed.py --data data/heldout --split test --frames 81 --threads 2
    mkdir -p data/old_weights && git archive 95e043d coff/weights | tar -x -C data/old_weights   # the old front-grid weights
    .venv/bin/python bench/eval_speed.py --data data/heldout --split test --frames 81 --threads 2 \\
        --same-weights data/old_weights/coff/weights

(Three evals of 81 frames x 7 methods per ``--repeats``, after three one-frame warm-ups.  A quick check
of the bench itself: the ``make bench`` set, ``--data bench_data --frames 1 --no-warmup``.)

Target (issue #27): ``coff eval`` of 81 frames x 7 methods (the default per-method protocol,
``--no-studies --bootstrap 0``) >= 2x faster than today's code, in the same run.

Three runs of the same command, the same .venv python, the same data and thread count:

    (a) old      the code of ``--commit`` (default 95e043d, the last commit before the runtime), checked
                 out with ``git worktree add --detach`` into a temporary folder and run with
                 ``PYTHONPATH=<that folder> python -m coff.cli eval ...`` (removed at the end)
    (b) torch    the working tree, ``--backend torch`` (this and the rows below: one process, the default)
    (bN) torch, --workers N  the same with ``--workers N`` (``--workers-row N``, default 2; 0 skips it)
    (c) auto     the working tree, ``--backend auto`` (each part on the runtime it times faster here)
    (d) auto bf16  the working tree, ``--backend auto --precision bf16`` (where the CPU has bfloat16)
    (e) auto int8  the working tree, ``--backend auto --precision int8`` (the extractor and the RPN + head
                 quantised; its untimed warm-up runs the 8 frames whose inputs calibrate them, so the timed
                 run loads the cached graphs)

Each is run once untimed on 8 frames per thread first (as many workers as the timed run: each worker
times and caches its own runtime choice; bytecode of the checked-out tree, the runtime's graph export
into its cache, the data in the page cache), then ``--repeats`` times, all interleaved (the order
rotates); the table gives the median wall seconds of the whole command (start to exit), the eval's own
``seconds`` from metrics.json, and ``x`` = (a)'s median / this median.

The two commits may ship weights on different grids (before the runtime: the front grid; after it, the
360-degree one, about twice the cells): each row prints the grid of its weights, read from its
metrics.json ``config`` (each weight's ``source`` resolved by that run's own code to its YAML), and the
scoring region.  A speed-up across grids mixes the code with the size of the problem; ``--same-weights
DIR`` passes ``--weights-dir DIR`` to every run (both commits accept it; DIR holds ``<name>.safetensors``
and ``<name>.yaml`` or ``<name>/`` run folders named as the per-method protocol's weights), so the code
alone is compared: the old code cannot read today's 360-degree weights (``model.point_axes``), today's
code reads the old front-grid ones (extracted from 95e043d as above).  The last columns compare AP@0.5 (all frames) with (a)
and (b): the runtime must not change the boxes (issue #27: the same AP to 0.1 point).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("ego", "late", "early", "fcooper", "coff_noenh", "coff", "attfuse")
TARGET_X = 2.0  # issue #27: >= 2x faster than today's code

# Run inside each tree (its own PYTHONPATH): which coff is imported, and the grid of each weight source.
GRID_SCRIPT = """
import json, sys
import yaml
import coff
from coff.model.detector import resolve_weights
out = {"__file__": coff.__file__, "grids": {}}
for key, src in json.loads(sys.argv[1]).items():
    _, config = resolve_weights(src)
    with open(config) as f:
        grid = yaml.safe_load(f)["model"]["grid"]
    out["grids"][key] = [list(grid["x_range"]), list(grid["y_range"]), grid["cell"]]
print(json.dumps(out))
"""


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, check=True, capture_output=True, text=True).stdout.strip()


def _env(tree: Path, threads: int) -> dict:
    return {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}


def eval_command(args, out: Path, backend: str | None, frames: int, workers: str | None = None) -> list[str]:
    cmd = [sys.executable, "-m", "coff.cli", "eval", "--data", str(Path(args.data).resolve()), "--split", args.split,
           "--out", str(out), "--no-studies", "--bootstrap", "0", "--max-frames", str(frames), "--device", "cpu"]
    if args.same_weights:
        cmd += ["--weights-dir", str(Path(args.same_weights).resolve())]
    if backend is not None:
        name, _, precision = backend.partition(" ")
        cmd += ["--backend", name] + (["--precision", precision] if precision else [])
    if workers is not None:
        cmd += ["--workers", workers]
    return cmd


def run_eval(args, run: dict, out: Path, frames: int) -> float:
    """Wall seconds of one `coff eval` of ``run`` (its tree on PYTHONPATH), from a neutral folder."""
    cmd = eval_command(args, out, run["backend"], frames, run.get("workers"))
    t0 = time.perf_counter()
    done = subprocess.run(cmd, env=_env(run["tree"], args.threads), cwd=out.parent, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode:
        raise SystemExit(f"{run['label']}: `{' '.join(cmd)}` exited {done.returncode}:\n{done.stderr[-3000:]}")
    return wall


def describe(run: dict, metrics: dict, threads: int) -> dict:
    """Grid of the weights, scoring region, AP@0.5 per method and the coff module that ran (from metrics.json)."""
    config = metrics.get("config", {})
    sources = {key: w["source"] for key, w in config.get("weights", {}).items()}
    done = subprocess.run([sys.executable, "-c", GRID_SCRIPT, json.dumps(sources)], env=_env(run["tree"], threads),
                          cwd=run["tree"], capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(f"{run['label']}: reading the weights' grids failed:\n{done.stderr[-2000:]}")
    info = json.loads(done.stdout.strip().splitlines()[-1])
    grids = set()
    for x_range, y_range, cell in info["grids"].values():
        kind = "360-degree" if x_range[0] < 0 else "front"
        grids.add(f"{kind} x [{x_range[0]:g}, {x_range[1]:g}] y [{y_range[0]:g}, {y_range[1]:g}] m, {cell:g} m")
    ap = {}
    for method in METHODS:
        try:
            ap[method] = 100.0 * metrics["methods"][method]["all"]["all"]["ap"]
        except (KeyError, TypeError):
            ap[method] = float("nan")
    region = config.get("eval", {}).get("region", "the whole grid (no region option)")
    return {"grid": "; ".join(sorted(grids)), "region": region, "ap": ap, "module": info["__file__"],
            "own_s": config.get("seconds"), "weights_dir": args_weights(config)}


def args_weights(config: dict) -> str:
    sources = {str(w.get("source")) for w in config.get("weights", {}).values()}
    return "shipped" if all("/" not in s for s in sources) else "--weights-dir"


def _ap_diff(a: dict, b: dict) -> str:
    diffs = [abs(a[m] - b[m]) for m in METHODS if a[m] == a[m] and b[m] == b[m]]
    return f"{max(diffs):.2f}" if diffs else "n/a"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="OPV2V-layout dataset root")
    parser.add_argument("--split", default="test")
    parser.add_argument("--frames", type=int, default=81, help="coff eval --max-frames (the issue: 81)")
    parser.add_argument("--commit", default="95e043d", help="the code to compare with (default: before the runtime)")
    parser.add_argument("--same-weights", metavar="DIR",
                        help="--weights-dir DIR for every run, so the code alone is compared (e.g. the old commit's "
                             "coff/weights, extracted with git archive)")
    parser.add_argument("--threads", type=int, default=2, help="OMP_NUM_THREADS of every run (torch and runtimes)")
    parser.add_argument("--repeats", type=int, default=1, help="timed runs of each, interleaved")
    parser.add_argument("--no-warmup", action="store_true", help="skip the untimed warm-up run of each")
    parser.add_argument("--workers-row", type=int, default=2, metavar="N",
                        help="add (bN), the working tree's torch with --workers N (0: skip; the others run the "
                             "default, one process)")
    args = parser.parse_args()
    commit = _git("rev-parse", "--verify", f"{args.commit}^{{commit}}")
    head = _git("rev-parse", "--short", "HEAD") + (" + uncommitted changes" if _git("status", "--porcelain",
                                                                                   "--untracked-files=no") else "")
    load = os.getloadavg()
    print(f"coff eval of {args.frames} frames of {args.data} ({args.split}) x 7 methods, --no-studies --bootstrap 0, "
          f"{args.threads} threads, weights {args.same_weights or 'shipped by each commit'}, "
          f"{args.repeats} timed run(s) each; (a) = {commit[:10]}, working tree = {head}")
    print(f"load average before: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} CPUs\n", flush=True)
    with tempfile.TemporaryDirectory(prefix="coff-eval-speed-") as tmp:
        tmp = Path(tmp)
        tree = tmp / "old"
        _git("worktree", "add", "--detach", str(tree), commit)
        try:
            runs = [{"label": "(a) old", "code": commit[:10], "tree": tree, "backend": None},
                    {"label": "(b) torch", "code": head, "tree": ROOT, "backend": "torch"},
                    {"label": "(c) auto", "code": head, "tree": ROOT, "backend": "auto"}]
            if args.workers_row:  # what --workers adds
                runs[2:2] = [{"label": f"(b{args.workers_row}) torch, --workers {args.workers_row}", "code": head,
                              "tree": ROOT, "backend": "torch", "workers": str(args.workers_row)}]
            from coff.eval.parallel import MIN_FRAMES_PER_WORKER
            from coff.model.export import warm_up_calls
            from coff.model.runtime import bf16_supported

            if bf16_supported():
                runs.append({"label": "(d) auto bf16", "code": head, "tree": ROOT, "backend": "auto bf16"})
            runs.append({"label": "(e) auto int8", "code": head, "tree": ROOT, "backend": "auto int8"})
            for k, run in enumerate(runs):
                run["out"], run["walls"] = tmp / f"run{k}", []
                run["out"].mkdir()
                if not args.no_warmup:
                    # As many workers as an auto timed run would have (each times and caches its own runtime
                    # choice), and in int8 the frames whose inputs calibrate the graphs, then cached.
                    precision = (run["backend"] or "").partition(" ")[2] or "fp32"
                    frames = max(warm_up_calls(precision), MIN_FRAMES_PER_WORKER) * args.threads
                    run_eval(args, run, run["out"] / "warmup", frames)
            for r in range(args.repeats):
                for run in runs[r % len(runs):] + runs[:r % len(runs)]:  # rotate who goes first
                    wall = run_eval(args, run, run["out"] / f"timed{r}", args.frames)
                    run["walls"].append(wall)
                    print(f"  {run['label']}: {wall:.1f} s", flush=True)
            for run in runs:
                metrics = json.loads((run["out"] / f"timed{args.repeats - 1}" / "metrics.json").read_text())
                run.update(describe(run, metrics, args.threads))
                run["wall"] = statistics.median(run["walls"])
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, capture_output=True)
            subprocess.run(["git", "worktree", "prune"], cwd=ROOT, capture_output=True)
    old = runs[0]
    torch_run = next(r for r in runs if r["label"] == "(b) torch")
    auto_run = next(r for r in runs if r["label"] == "(c) auto")
    print("\n| run | code | backend | grid of the weights | region | weights | wall s (median) | eval's own s | "
          "x vs (a) | AP@0.5 max diff vs (a), points | vs (b) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for run in runs:
        backend = (run["backend"] or "eager torch (no runtime)") + (f", --workers {run['workers']}"
                                                                   if run.get("workers") else "")
        if backend.startswith("auto"):
            from coff.model.runtime import resolve_backend  # the working tree's choice (imports no torch)

            backend = f"{backend} = {resolve_backend('auto')}"
        print(f"| {run['label']} | {run['code']} | {backend} | {run['grid']} | {run['region']} | {run['weights_dir']} | "
              f"{run['wall']:.1f} | {run['own_s']} | {old['wall'] / run['wall']:.2f}x | {_ap_diff(run['ap'], old['ap'])} | "
              f"{_ap_diff(run['ap'], torch_run['ap'])} |")
    print("\nAP@0.5 (all frames, %) per method\n")
    print("| run | " + " | ".join(METHODS) + " |")
    print("|---|" + "---|" * len(METHODS))
    for run in runs:
        print(f"| {run['label']} | " + " | ".join(f"{run['ap'][m]:.1f}" for m in METHODS) + " |")
    same_grid = old["grid"] == auto_run["grid"]
    speed = old["wall"] / auto_run["wall"]
    print(f"\nTarget (issue #27): (c) >= {TARGET_X:g}x faster than (a): {speed:.2f}x "
          f"{'ok' if speed >= TARGET_X else '**MISSED**'}"
          + ("" if same_grid else " -- the grids differ: read it with --same-weights for the code alone"))
    print("modules that ran: " + "; ".join(f"{r['label']} {Path(r['module']).parent}" for r in runs))
    load = os.getloadavg()
    print(f"load average after: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
