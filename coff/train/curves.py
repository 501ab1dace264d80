"""The loss curve of a run: ``metrics.jsonl`` (written by the training loop) -> PNG."""
from __future__ import annotations

from pathlib import Path

from matplotlib.figure import Figure


def read_metrics(path: str | Path) -> tuple[list[dict], list[dict]]:
    """Split a run's metrics.jsonl into (training rows, validation rows); a torn last line is dropped."""
    from coff.train.checkpoint import read_metrics as read_rows

    rows = read_rows(Path(path).parent)  # the one reader of metrics.jsonl (torn lines, errors naming the line)
    return [r for r in rows if "total" in r], [r for r in rows if "val_loss" in r]


def plot_loss_curve(runs: dict[str, str | Path], out: str | Path) -> Path:
    """Training loss (and validation loss as markers) against step, one line per named run."""
    fig = Figure(figsize=(7, 4), dpi=120)
    ax = fig.add_subplot()
    for name, run_dir in runs.items():
        train, val = read_metrics(Path(run_dir) / "metrics.jsonl")
        line, = ax.plot([r["step"] for r in train], [r["total"] for r in train], lw=0.8, label=f"{name} train")
        if val:
            ax.plot([r["step"] for r in val], [r["val_loss"] for r in val], "o--", color=line.get_color(),
                    label=f"{name} validation")
    ax.set_xlabel("step (batch of 2 cooperative frames)")
    ax.set_ylabel("loss (focal cls + smooth-L1 reg + dir)")
    ax.set_title("Training loss of the shipped weights")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out)
    return Path(out)


def last_quarter_gain(val_rows: list[dict], total_steps: int, key: str = "val_ap50") -> float:
    """AP points (x100) the last quarter of a run added: the last validation minus the one at 3/4.

    The reference is the last validation at or before step 0.75 * ``total_steps``.  A run counts as
    converged when this is below 1 point (docs/training.md).  NaN when either end is missing.
    """
    rows = [r for r in val_rows if r.get(key) is not None]
    early = [r for r in rows if r["step"] <= 0.75 * total_steps]
    if not rows or not early or rows[-1]["step"] < total_steps:
        return float("nan")
    return 100.0 * (rows[-1][key] - early[-1][key])


def plot_ap_curves(runs: dict[str, str | Path], out: str | Path, title: str = "Validation AP@0.5") -> Path:
    """Validation AP@0.5 (BEV, score >= 0.1 curve) against the run's own step, one line per named run."""
    fig = Figure(figsize=(7, 4), dpi=120)
    ax = fig.add_subplot()
    for name, run_dir in runs.items():
        _, val = read_metrics(Path(run_dir) / "metrics.jsonl")
        val = [r for r in val if r.get("val_ap50") is not None]
        ax.plot([r["step"] for r in val], [100 * r["val_ap50"] for r in val], "o-", ms=3, lw=1, label=name)
    ax.set_xlabel("fine-tuning step (batch of 2 cooperative frames)")
    ax.set_ylabel("AP@0.5 (%), validation frames")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    return Path(out)
