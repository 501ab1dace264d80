"""``coff eval --predictions``: score ``coff detect`` output exactly as ``coff eval`` scores its own.

The same ground truth (:func:`coff.eval.experiments.counted_gt`, with ``--gt-rule`` and the camera
filter), the same matching and AP, the same bootstrap intervals: for the same weights and frames,
AP from the files equals AP that ``coff eval --defence off`` computes in memory (``coff detect``
writes the fusion's boxes without the receiver's defence; tests/eval/test_cli_formats.py holds it
to 1e-9).
The files carry full-precision scores and the grid the detector used; a receiver or a grid that
differs from the one evaluated is an error, not a silent mismatch.
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
from tqdm import tqdm

from coff.data.datasets import open_dataset
from coff.data.errors import DataError
from coff.data.types import Detections
from coff.eval.camera_filter import camera_filtered
from coff.eval.ground_truth import counted_gt
from coff.eval.records import EvalConfig, FrameRecord, by_scenario, scenario_kind
from coff.eval.summaries import counts_block
from coff.fusion.prediction_file import grid_record  # written by coff detect, checked here
from coff.geometry.grid import BEVGrid


def read_prediction(path: Path) -> dict:
    """One ``coff detect`` JSON -> its record, with ``detections`` (a Detections) checked."""
    try:
        record = json.loads(Path(path).read_text())
    except OSError as err:
        raise DataError(path, None, f"cannot read prediction file: {err}") from err
    except json.JSONDecodeError as err:
        raise DataError(path, None, f"invalid JSON: {err}") from err
    for key in ("frame", "method", "boxes", "scores"):
        if key not in record:
            raise DataError(path, key, "missing required key")
    try:
        record["detections"] = Detections.from_json(record)
    except (TypeError, ValueError) as err:
        raise DataError(path, "boxes", f"not (N, 7) boxes with N scores: {err}") from err
    return record


def _prediction_files(folder: Path) -> dict[tuple[str, str], Path]:
    if not Path(folder).is_dir():
        raise DataError(folder, None, "predictions folder not found")
    return {(p.parent.name, p.stem): p for p in sorted(Path(folder).glob("*/*.json"))}


def _check_coverage(frames: list[tuple[str, str]], files: dict, folder: Path, split_dir: Path,
                    partial: bool) -> None:
    missing = [f for f in frames if f not in files]
    if missing:
        first = ", ".join(f"{s}/{t}" for s, t in missing[:3])
        raise DataError(folder, None, f"{len(missing)} of the {len(frames)} frames of {split_dir} have no prediction "
                                      f"file (first: {first}); run coff detect on the same split, or --max-frames")
    extra = sorted(set(files) - set(frames))
    if extra and not partial:
        warnings.warn(f"{folder}: {len(extra)} prediction files match no frame evaluated here "
                      f"(first: {extra[0][0]}/{extra[0][1]}); they are ignored", stacklevel=3)


def _one_value(records: list[dict], key: str, folder: Path, default=None):
    values = {json.dumps(r.get(key, default), sort_keys=True) for r in records}
    if len(values) > 1:
        raise DataError(folder, key, f"the prediction files disagree: {sorted(values)[:3]}")
    return records[0].get(key, default) if records else default


def evaluate_predictions(data: Path, split: str, predictions: Path, out: Path, cfg: EvalConfig | None = None,
                         format: str = "auto", ego: int | None = None, max_frames: int | None = None,
                         progress: bool = True) -> tuple[dict, Path]:
    """Score every frame's prediction file; write and return ``OUT/predictions_metrics.json``."""
    from coff.eval import stats
    from coff.eval.report import write_metrics

    cfg = cfg or EvalConfig()
    dataset = open_dataset(data, split, format=format, ego=ego)
    frames = [(s, t) for s in dataset.scenarios() for t in dataset.timestamps(s)][:max_frames]
    if not frames:
        raise FileNotFoundError(f"no frames in {dataset.split_dir}")
    files = _prediction_files(predictions)
    _check_coverage(frames, files, predictions, dataset.split_dir, partial=max_frames is not None)
    loaded = [read_prediction(files[f]) for f in frames]
    method = _one_value(loaded, "method", predictions)
    grid_fields = _one_value(loaded, "grid", predictions)
    grid = BEVGrid(**{k: tuple(v) if isinstance(v, list) else v for k, v in grid_fields.items()}) \
        if grid_fields else BEVGrid()
    threshold = _one_value(loaded, "score_threshold", predictions)
    if threshold is not None and threshold > cfg.cache_score_threshold:
        warnings.warn(f"{predictions}: detections were kept from score {threshold} up, coff eval keeps them from "
                      f"{cfg.cache_score_threshold}: AP covers less of the curve", stacklevel=2)
    records = []
    for (scenario, timestamp), record in tqdm(list(zip(frames, loaded)), desc="score predictions",
                                              disable=not progress, unit="frame"):
        frame = dataset.frame(scenario, timestamp)
        receiver = record["frame"].get("receiver")
        if receiver != frame.receiver.cav_id:
            raise DataError(files[scenario, timestamp], "frame.receiver",
                            f"predicted for receiver {receiver}, but this split's receiver is {frame.receiver.cav_id} "
                            "(pass the same --ego to coff detect and coff eval)")
        gt_boxes, gt_stats = counted_gt(frame, grid, cfg)
        row = FrameRecord(scenario, scenario_kind(scenario), "", timestamp, len(frame.senders), gt_boxes, gt_stats)
        row.detections[method], ignored = camera_filtered(frame, record["detections"], cfg)
        if ignored is not None:
            row.ignored[method] = ignored
        records.append(row)
    methods = {method: by_scenario(records, method, cfg)}
    intervals = stats.summary_intervals(records, [method], cfg)
    summary = {"config": {"data": str(data), "split": split, "predictions": str(predictions), "method": method,
                          "model_id": _one_value(loaded, "model_id", predictions), "eval": cfg.to_dict(),
                          "grid": grid_record(grid), "frames": len(records)},
               "counts": counts_block(records),
               "methods": stats.with_intervals(methods, intervals["methods"])}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return summary, write_metrics(summary, out / "predictions_metrics.json")


def predictions_table(summary: dict) -> str:
    """A few lines: AP and precision / recall at the confidence threshold, per scenario kind."""
    method = summary["config"]["method"]
    lines = [f"{method} from {summary['config']['predictions']} ({summary['counts']['all']['frames']} frames)",
             f"{'scenario':<13} {'AP@0.5':>8} {'precision':>10} {'recall':>8} {'GT':>6}"]
    for scenario, bins in summary["methods"][method].items():
        block = bins["all"]
        if not block["gt"]:
            continue
        lines.append(f"{scenario:<13} {_pct(block['ap']):>8} {_pct(block['precision']):>10} "
                     f"{_pct(block['recall']):>8} {block['gt']:>6}")
    return "\n".join(lines)


def _pct(value) -> str:
    return "–" if value is None or not np.isfinite(value) else f"{100 * value:.1f}"
