"""Validation curves and the convergence table of a study's runs (docs/training.md).

    .venv/bin/python scripts/training_curves.py RUNS_DIR OUT_PNG NAME...

Prints one markdown row per run: steps done of planned, the first and last validation AP@0.5, and the
AP points its last quarter added (converged: < 1).
"""
from __future__ import annotations

import sys
from pathlib import Path

from coff.model.config import TrainConfig
from coff.train.curves import last_quarter_gain, plot_ap_curves, read_metrics


def main(runs_dir: str, out: str, names: list[str]) -> None:
    runs = {n: Path(runs_dir) / n for n in names if (Path(runs_dir) / n / "metrics.jsonl").is_file()}
    plot_ap_curves(runs, out)
    print("| run | steps (planned) | total steps from scratch | AP@0.5 first | AP@0.5 last | last quarter adds | converged |")
    print("|---|---|---|---|---|---|---|")
    for name, run in runs.items():
        train, val = read_metrics(run / "metrics.jsonl")
        cfg = TrainConfig.from_yaml(run / "config.yaml")
        planned, done = cfg.steps, (train[-1]["step"] if train else 0)
        aps = [r["val_ap50"] for r in val if r.get("val_ap50") is not None]
        gain = last_quarter_gain(val, planned)
        verdict = "—" if gain != gain else ("yes" if gain < 1 else "no")
        first, last = (f"{100 * aps[0]:.1f}", f"{100 * aps[-1]:.1f}") if aps else ("—", "—")
        print(f"| `{name}` | {done} ({planned}) | {cfg.total_steps} | {first} | {last} | "
              f"{'—' if gain != gain else f'{gain:+.1f}'} | {verdict} |")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
