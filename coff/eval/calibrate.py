"""Calibrating CoFF's constants (t1, t2, c1, c2, x_max, Y) on a user's own data.

The paper says its constants "are derived from intensive experiments on our autonomous
platform"; on another encoder the scale of S can be entirely different (every sender could land
in one branch of X).  So: encode the validation split once, keep the maps, and run a coordinate
search where each candidate only re-runs fusion + head + decode; then compare the calibrated
constants with the paper's on the test split.  The result is a FusionConfig YAML that
``coff eval --fusion-config`` accepts.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
import torch
import yaml
from tqdm import tqdm

from coff.data.types import CoopFrame, Detections
from coff.eval import metrics
from coff.eval.encoding import encode_frame
from coff.eval.ground_truth import counted_gt
from coff.eval.received import selected_senders
from coff.eval.records import EvalConfig, FrameRecord, evaluate_records, scenario_kind
from coff.fusion.config import PAPER_CONSTANTS, FusionConfig
from coff.fusion.coff import branch_shares, enhancement_x
from coff.fusion.pipeline import decode_heads, fuse_maps

CALIBRATED_KEYS = tuple(PAPER_CONSTANTS)
FIXED_CANDIDATES = {
    "c1": (0.8, 1.0, 1.2, 1.5, 2.0),
    "c2": (1.0, 1.2, 1.5, 1.8, 2.2),
    "x_max": (1.0, 1.2, 1.5, 1.8, 2.2, 2.7),
    "y": (1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0),
}
S_QUANTILES = (10, 25, 50, 75, 90)  # t1 / t2 candidates are taken where the observed S actually lies


@dataclass
class SearchResult:
    """Best parameters, their score, and every (parameters, score) tried in order."""

    best: dict[str, float]
    score: float
    history: list[tuple[dict[str, float], float]] = field(default_factory=list)


def coordinate_search(objective: Callable[[dict], float], start: dict[str, float],
                      candidates: dict[str, Sequence[float]], rounds: int = 2,
                      is_valid: Callable[[dict], bool] | None = None, progress: bool = False) -> SearchResult:
    """Maximise ``objective`` one parameter at a time over its candidates, for up to ``rounds`` passes.

    Each parameter takes the best of its candidates with the others held at their current best;
    a candidate must beat the current score strictly (ties keep the earlier value, so the start
    wins ties; a start that ``is_valid`` rejects loses to any valid candidate).  Stops early when a
    pass changes nothing.  Scores are memoised.
    """
    seen: dict[tuple, float] = {}
    history: list[tuple[dict[str, float], float]] = []

    def score_of(params: dict) -> float:
        key = tuple(sorted(params.items()))
        if key not in seen:
            value = float(objective(dict(params)))
            seen[key] = value if math.isfinite(value) else -math.inf
            history.append((dict(params), seen[key]))
        return seen[key]

    best = dict(start)
    best_score = score_of(best)
    if is_valid is not None and not is_valid(best):
        best_score = -math.inf  # the start is scored (and recorded) but any valid trial replaces it
    total = rounds * sum(len(v) for v in candidates.values())
    bar = tqdm(total=total, desc="calibrate", disable=not progress, unit="cand")
    for _ in range(rounds):
        changed = False
        for name, values in candidates.items():
            for value in values:
                bar.update(1)
                trial = {**best, name: float(value)}
                if trial == best or (is_valid is not None and not is_valid(trial)):
                    continue
                score = score_of(trial)
                if score > best_score:
                    best, best_score, changed = trial, score, True
        if not changed:
            break
    bar.close()
    return SearchResult(best, score_of(best), history)  # the real score, also of a start nothing replaced


def valid_constants(params: dict) -> bool:
    """The X rule needs 0 <= t1 <= t2."""
    return 0 <= params["t1"] <= params["t2"]


def candidate_grid(s_observed: np.ndarray, start: dict[str, float]) -> dict[str, tuple[float, ...]]:
    """Candidates per constant: fixed grids for c1, c2, x_max, Y; S quantiles plus the start for t1, t2."""
    s = np.asarray(s_observed, dtype=float)
    s = s[np.isfinite(s)]
    quantiles = [float(f"{q:.4g}") for q in np.percentile(s, S_QUANTILES)] if len(s) else []
    thresholds = tuple(sorted({*quantiles, start["t1"], start["t2"], PAPER_CONSTANTS["t1"], PAPER_CONSTANTS["t2"]}))
    return {"t1": thresholds, "t2": thresholds, **FIXED_CANDIDATES}


@dataclass
class CachedFrame:
    """A frame's encoder maps stored cell-sparse (background cells are exactly zero) + its GT."""

    scenario: str
    kind: str
    timestamp: str
    shape: tuple[int, int, int]
    cells: list[torch.Tensor]  # per agent: flat indices of non-zero cells
    values: list[torch.Tensor]  # per agent: (C, K) values of those cells
    transforms: list[np.ndarray]
    gt_boxes: np.ndarray
    gt_stats: dict[str, int]

    def maps(self) -> torch.Tensor:
        """(1 + K, C, H, W) dense maps, rebuilt exactly."""
        c, h, w = self.shape
        out = torch.zeros(len(self.cells), c, h * w, dtype=self.values[0].dtype, device=self.values[0].device)
        for k, (idx, vals) in enumerate(zip(self.cells, self.values)):
            out[k][:, idx] = vals
        return out.reshape(len(self.cells), c, h, w)


def cache_frames(detector, frames: Iterable[CoopFrame], fusion_cfg: FusionConfig, cfg: EvalConfig,
                 n_frames: int | None = None, progress: bool = True) -> list[CachedFrame]:
    """Encode every frame once and keep the maps cell-sparse."""
    cached = []
    grid = detector.cfg.grid
    for frame in tqdm(frames, total=n_frames, desc="encode", disable=not progress, unit="frame"):
        senders = selected_senders(frame, fusion_cfg)
        encoded = encode_frame(detector, frame, senders, fusion_cfg)
        maps = encoded.fusion_inputs().detach()
        flat = maps.reshape(maps.shape[0], maps.shape[1], -1)  # (1 + K, C, H*W)
        cells = [torch.nonzero(m.abs().amax(dim=0) > 0).flatten() for m in flat]
        gt_boxes, gt_stats = counted_gt(frame, grid, cfg)
        cached.append(CachedFrame(frame.scenario, scenario_kind(frame.scenario), frame.timestamp,
                                  tuple(maps.shape[1:]), cells, [m[:, idx] for m, idx in zip(flat, cells)],
                                  encoded.transforms, gt_boxes, gt_stats))
    return cached


def detect_cached(detector, frame: CachedFrame, method: str, fusion_cfg: FusionConfig,
                  score_threshold: float) -> tuple[Detections, list]:
    """Fusion + head + decode of one cached frame (feature-level methods and ego)."""
    maps = frame.maps()
    with torch.no_grad():
        fused, infos = fuse_maps(maps[0], list(maps[1:]), frame.transforms, detector.cfg.grid, method, fusion_cfg)
        out = detector.head(fused[None])  # (1, C, H, W) -> head maps
        dets = decode_heads(detector, out, fusion_cfg, score_threshold)[0]
    return dets, infos


def records_for(detector, cached: Sequence[CachedFrame], configs: dict[str, tuple[str, FusionConfig]],
                cfg: EvalConfig) -> list[FrameRecord]:
    """FrameRecords holding one detection set per named (method, FusionConfig)."""
    records = []
    for frame in cached:
        record = FrameRecord(frame.scenario, frame.kind, "", frame.timestamp, len(frame.cells) - 1,
                             frame.gt_boxes, frame.gt_stats)
        for name, (method, fusion_cfg) in configs.items():
            record.detections[name], infos = detect_cached(detector, frame, method, fusion_cfg,
                                                           cfg.cache_score_threshold)
            if infos:
                record.infos[name] = [{"s": np.asarray(i.s).tolist()} for i in infos]
        records.append(record)
    return records


def ap_objective(detector, cached: Sequence[CachedFrame], base: FusionConfig, cfg: EvalConfig) -> Callable[[dict], float]:
    """params -> AP (IoU 0.5, all scores, whole split) of CoFF with those constants."""
    def objective(params: dict) -> float:
        fusion_cfg = dataclasses.replace(base, **params)
        frames = []
        for frame in cached:
            dets, _ = detect_cached(detector, frame, "coff", fusion_cfg, cfg.cache_score_threshold)
            frames.append(metrics.FrameEval(dets.boxes, dets.scores, frame.gt_boxes))
        result = metrics.evaluate(frames, iou_threshold=cfg.iou_threshold, score_threshold=cfg.score_threshold,
                                  bins=cfg.bins, iou=cfg.iou)
        return float(result["all"]["ap"])
    return objective


def observed_senders(detector, cached: Sequence[CachedFrame], base: FusionConfig) -> tuple[np.ndarray, np.ndarray]:
    """Every S of every sender (and channel) on the cached frames under ``base.s_mode``, with its A_o/A."""
    values, shares = [], []
    for frame in cached:
        if len(frame.cells) < 2:
            continue
        maps = frame.maps()
        with torch.no_grad():
            _, infos = fuse_maps(maps[0], list(maps[1:]), frame.transforms, detector.cfg.grid, "coff", base)
        for info in infos:
            s = np.ravel(info.s).tolist()
            values.extend(s)
            shares.extend([info.overlap_fraction] * len(s))
    return np.asarray(values, dtype=float), np.asarray(shares, dtype=float)


@dataclass(frozen=True)
class Decision:
    """Whether X decides on the validation senders: no branch holds more than ``max_branch_share`` of
    them and X's spread (p90 - p10) is at least ``min_x_spread`` (issue #18: a constant X is F-Cooper
    with a gain).  ``max_branch_share`` 1 and ``min_x_spread`` 0 accept every rule."""

    max_branch_share: float = 0.8
    min_x_spread: float = 0.2

    def measure(self, params: dict, s: np.ndarray, shares: np.ndarray) -> dict:
        """Branch shares (S < t1 / middle / S >= t2) and X's p10, p90 and spread under ``params``."""
        if len(s) == 0:
            return {"branches": [0.0, 0.0, 0.0], "x_p10": None, "x_p90": None, "x_spread": 0.0}
        cfg = FusionConfig(**{k: params[k] for k in CALIBRATED_KEYS})
        x = enhancement_x(torch.as_tensor(s), torch.as_tensor(shares), cfg).numpy()
        p10, p90 = np.percentile(x, [10, 90])
        return {"branches": list(branch_shares(s, cfg)), "x_p10": float(p10), "x_p90": float(p90),
                "x_spread": float(p90 - p10)}

    def holds(self, measured: dict) -> bool:
        return max(measured["branches"]) <= self.max_branch_share and measured["x_spread"] >= self.min_x_spread


@dataclass
class CalibrationResult:
    calibrated: FusionConfig
    search: SearchResult
    validate: dict  # AP on the validation split: paper vs calibrated
    test: dict  # near/far/all blocks on the test split: paper vs calibrated (+ fcooper)
    s_observed: dict
    decision: dict = field(default_factory=dict)  # the Decision asked for, and what paper / calibrated give

    def to_dict(self) -> dict:
        return {"calibrated": {k: getattr(self.calibrated, k) for k in CALIBRATED_KEYS},
                "paper": dict(PAPER_CONSTANTS), "s_mode": self.calibrated.s_mode,
                "validate_ap": self.validate, "test": self.test, "s_observed": self.s_observed,
                "decision": self.decision, "candidates_tried": len(self.search.history)}


def calibrate(detector, val_frames: Sequence[CachedFrame], test_frames: Sequence[CachedFrame],
              base: FusionConfig | None = None, cfg: EvalConfig | None = None, rounds: int = 2,
              candidates: dict[str, Sequence[float]] | None = None, progress: bool = True,
              decision: Decision = Decision()) -> CalibrationResult:
    """Coordinate search of CoFF's constants on ``val_frames``; paper vs calibrated on ``test_frames``.

    Only constants under which X decides (``decision``) on the validation senders can be chosen; if
    no candidate tried lets it decide, the paper's stay and ``decision["calibrated"]["holds"]`` is False.
    """
    base = base or FusionConfig()
    cfg = cfg or EvalConfig()
    paper = dataclasses.replace(base, **PAPER_CONSTANTS)
    start = {k: getattr(paper, k) for k in CALIBRATED_KEYS}
    s, shares = observed_senders(detector, val_frames, paper)
    grid = candidates or candidate_grid(s, start)
    search = coordinate_search(ap_objective(detector, val_frames, base, cfg), start, grid, rounds,
                               lambda p: valid_constants(p) and decision.holds(decision.measure(p, s, shares)),
                               progress)
    calibrated = dataclasses.replace(base, **search.best)
    decided = {name: decision.measure(params, s, shares) for name, params in
               (("paper", start), ("calibrated", search.best))}
    for block in decided.values():
        block["holds"] = decision.holds(block)
    test = {}
    if test_frames:
        records = records_for(detector, test_frames, {"paper": ("coff", paper), "calibrated": ("coff", calibrated),
                                                      "fcooper": ("fcooper", paper), "ego": ("ego", paper)}, cfg)
        test = {name: evaluate_records(records, name, cfg) for name in ("ego", "fcooper", "paper", "calibrated")}
    s_stats = {"n": int(len(s))}
    if len(s):
        s_stats.update({f"p{q}": float(v) for q, v in zip(S_QUANTILES, np.percentile(s, S_QUANTILES))})
    validate = {"paper": search.history[0][1], "calibrated": search.score}
    decided["asked"] = dataclasses.asdict(decision)
    return CalibrationResult(calibrated, search, validate, test, s_stats, decided)


def write_calibration(result: CalibrationResult, path: str | Path) -> Path:
    """FusionConfig YAML (under ``fusion:``) with the calibration record beside it (``calibration:``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"fusion": result.calibrated.to_dict(), "calibration": _plain(result.to_dict())}
    path.write_text("# coff calibrate: FusionConfig for `coff eval --fusion-config` (only `fusion:` is read)\n"
                    + yaml.safe_dump(doc, sort_keys=False))
    return path


def _plain(value):
    """numpy / NaN -> YAML-safe python values (NaN -> None)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(float(value)) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def run_calibration(data: Path, weights: str = "default", out: Path = Path("calib.yaml"), val_split: str = "validate",
                    test_split: str | None = "test", base: FusionConfig | None = None, cfg: EvalConfig | None = None,
                    rounds: int = 2, max_frames: int | None = None, device: str = "auto",
                    progress: bool = True, format: str = "auto",
                    ego: int | None = None, decision: Decision = Decision()) -> tuple[CalibrationResult, Path]:
    """``coff calibrate``: cache both splits' maps, search on validation, compare on test, write YAML.

    ``format`` / ``ego`` open the splits as :func:`coff.data.datasets.open_dataset` does."""
    import itertools

    from coff.data.datasets import open_dataset
    from coff.eval.demo_data import dataset_frames
    from coff.model.device import resolve_device
    from coff.model.detector import load_detector

    base = base or FusionConfig()
    cfg = cfg or EvalConfig()
    detector = load_detector(weights, device=resolve_device(device))

    def cached(split: str) -> list[CachedFrame]:
        dataset = open_dataset(data, split, format=format, ego=ego)
        n = len(dataset) if max_frames is None else min(max_frames, len(dataset))
        return cache_frames(detector, itertools.islice(dataset_frames(dataset), n), base, cfg, n, progress)

    val = cached(val_split)
    if not val:
        raise FileNotFoundError(f"no frames in {Path(data) / val_split}")
    test = cached(test_split) if test_split else []
    result = calibrate(detector, val, test, base, cfg, rounds, progress=progress, decision=decision)
    return result, write_calibration(result, out)
