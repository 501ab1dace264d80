"""What the per-agent yaml costs a reader: coff's writer (only the vehicles each agent sees) against
listing every vehicle of the scene, and the restricted numpy loader on V2V4Real-encoded files.

usage: python bench/formats.py [--seed 5] [--lidar vlp16] [--senders 2] [--repeats 5]
Prints one table: vehicles listed, bytes, and parse time with PyYAML's pure-Python loader (what
OpenCOOD's ``load_yaml`` uses) and with coff's loader. Results: docs/benchmarks.md ("Dataset files").
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from formats import write_v2v4real  # noqa: E402  (the tests' V2V4Real writer: the real encoding)

from coff.data.numpy_yaml import load_yaml_file  # noqa: E402
from coff.data.opv2v import GT_FILE, write_frame  # noqa: E402
from coff.sim.simulate import SimConfig, simulate_scenario  # noqa: E402


def _seconds(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def _row(name: str, path: Path, repeats: int) -> str:
    text = path.read_bytes()
    # OpenCOOD's load_yaml: yaml.load with the pure-Python yaml.Loader (it unpickles: used here only
    # on files this script has just written).
    pure = _seconds(lambda: yaml.load(text, Loader=yaml.Loader), repeats)
    ours = _seconds(lambda: load_yaml_file(path), repeats)
    doc = load_yaml_file(path)
    return (f"| {name} | {len(doc.get('vehicles') or {})} | {len(text) / 1e3:.1f} | {pure * 1e3:.1f} | "
            f"{ours * 1e3:.1f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--lidar", default="vlp16")
    parser.add_argument("--senders", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    frame = next(iter(simulate_scenario(SimConfig(scenario="intersection", lidar=args.lidar, n_senders=args.senders,
                                                  n_frames=1, seed=args.seed, split="test"))))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write_frame(root / "opv2v", "test", frame)
        scenario = root / "opv2v" / "test" / frame.scenario
        if args.senders == 1:
            write_v2v4real(root / "v2v4real", "test", frame)
        rows = [_row(f"agent {a.cav_id} (coff writer: what it sees)", scenario / str(a.cav_id) / f"{frame.timestamp}.yaml",
                     args.repeats) for a in frame.agents]
        rows.append(_row("every vehicle listed (as coff wrote before; = coff_gt file)",
                         scenario / GT_FILE.format(timestamp=frame.timestamp), args.repeats))
        if args.senders == 1:
            for name in ("0", "1"):
                rows.append(_row(f"V2V4Real-encoded vehicle {name} (numpy objects)",
                                 root / "v2v4real" / "test" / frame.scenario / name / f"{frame.timestamp}.yaml",
                                 args.repeats))
    print(f"{frame.scenario}/{frame.timestamp}: {len(frame.agents)} agents, {len(frame.gt.ids)} GT objects, "
          f"LiDAR {args.lidar}")
    print("| file | vehicles | kB | pure-Python PyYAML (ms) | coff loader (ms) |")
    print("|---|---|---|---|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
