"""Bootstrap intervals and paired differences (coff.eval.stats) against coff.eval.metrics."""
import json
import math

import numpy as np
import pytest

from coff.data.types import Detections
from coff.eval import metrics, stats
from coff.eval.metrics import ALL_RANGE, FrameEval
from coff.eval.records import EvalConfig, ExperimentRun, FrameRecord, Variant, evaluate_records, metric_frames
from coff.eval.report import main_table, significance_table, write_metrics, write_report
from coff.eval.summaries import summarize
from coff.fusion.config import FusionConfig

from test_eval_report_run import GRID, METHODS, _car, detector, tiny_run  # noqa: F401  (fixtures reused)

RANGES = {"all": ALL_RANGE, "near": (0.0, 20.0), "far": (20.0, math.inf)}


def car(x, y=0.0):
    return [x, y, 0.0, 4.0, 2.0, 1.5, 0.0]


def frame(dets, scores, gts):
    return FrameEval(np.array(dets, float).reshape(-1, 7), np.array(scores, float), np.array(gts, float).reshape(-1, 7))


def random_frames(n, seed, quantise=False, edge=False):
    """Cars with noisy detections of some of them plus clutter; ``edge``: everything near the 20 m split."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        n_gt = int(rng.integers(0, 7))
        xs = rng.uniform(17, 23, n_gt) if edge else rng.uniform(2, 50, n_gt)
        gt = np.array([car(x, y) for x, y in zip(xs, rng.uniform(-15, 15, n_gt))]).reshape(-1, 7)
        hit = gt[rng.random(n_gt) < 0.7].copy()
        hit[:, 0] += rng.normal(0, 0.6, len(hit))
        clutter = np.array([car(x, y) for x, y in zip(rng.uniform(2, 50, 3), rng.uniform(-15, 15, 3))])
        dets = np.concatenate([hit, clutter[: int(rng.integers(0, 4))]])
        scores = rng.uniform(0.05, 1.0, len(dets))
        out.append(FrameEval(dets, np.round(scores, 1) if quantise else scores, gt))
    return out


def _nan_equal(a, b):
    return (a is None and math.isnan(b)) or a == b


# ----------------------------------------------------------------------------- known answers

def test_all_weights_one_is_metrics_evaluate_exactly_hand_built():
    # frame A: 0.9 TP, 0.3 FP; frame B: 0.6 FP, 0.5 TP (a far GT at 30 m); hand AP over both = 5/6
    frames = [frame([car(10), car(40, 20)], [0.9, 0.3], [car(10)]),
              frame([car(40, -20), car(30, 4)], [0.6, 0.5], [car(30, 4)])]
    ref = metrics.evaluate(frames)
    assert ref["all"]["ap"] == pytest.approx(5 / 6)
    for name, distance_range in RANGES.items():
        point = stats.bootstrap_ci(frames, distance_range=distance_range, n_resamples=0)
        assert point["ap"] == ref[name]["ap"] and point["recall"] == ref[name]["recall"]
        assert point["ap_ci95"] is None and point["recall_ci95"] is None  # intervals off
        ones = stats.resample_metrics(frames, np.ones((3, 2), int), distance_range)
        assert np.all(ones["ap"] == ref[name]["ap"]) and np.all(ones["recall"] == ref[name]["recall"])
    assert stats.bootstrap_ci(frames)["ap"] == pytest.approx(5 / 6)


@pytest.mark.parametrize("quantise", [False, True])  # True: many tied scores
@pytest.mark.parametrize("edge", [False, True])  # True: many matches straddle the near / far edge
def test_all_weights_one_is_metrics_evaluate_exactly_random(quantise, edge):
    frames = random_frames(60, seed=3, quantise=quantise, edge=edge)
    ref = metrics.evaluate(frames, score_threshold=0.5)
    matches = stats.sort_matches(metrics.match_split(frames))
    for name, distance_range in RANGES.items():
        point = stats.bootstrap_ci(matches, distance_range=distance_range, n_resamples=0)
        assert _nan_equal(point["ap"], ref[name]["ap"]) and _nan_equal(point["recall"], ref[name]["recall"])


@pytest.mark.parametrize("quantise", [False, True])
def test_each_resample_is_metrics_evaluate_on_the_resampled_frames(quantise):
    """Row b == metrics.evaluate on the frames repeated weights[b] times (frames drawn 0 times dropped)."""
    rng = np.random.default_rng(7)
    for trial in range(6):
        frames = random_frames(int(rng.integers(2, 10)), seed=trial, quantise=quantise, edge=trial % 2 == 0)
        weights = rng.integers(0, 3, (12, len(frames)))
        matches = stats.sort_matches(metrics.match_split(frames))
        for distance_range in RANGES.values():
            got = stats.resample_metrics(matches, weights, distance_range)
            for row, w in enumerate(weights):
                resampled = [f for f, k in zip(frames, w) for _ in range(k)]
                want = metrics.evaluate(resampled, bins={"x": distance_range})["x"]
                for key in ("ap", "recall"):
                    if math.isnan(want[key]):
                        assert math.isnan(got[key][row])
                    else:
                        assert got[key][row] == pytest.approx(want[key], abs=1e-12)


def test_weights_are_multinomial_and_seeded():
    w = stats.bootstrap_weights(50, 200, seed=4)
    assert w.shape == (200, 50) and np.all(w.sum(axis=1) == 50) and w.min() >= 0
    np.testing.assert_array_equal(w, stats.bootstrap_weights(50, 200, seed=4))
    assert not np.array_equal(w, stats.bootstrap_weights(50, 200, seed=5))
    expected = np.random.default_rng(4).multinomial(50, np.full(50, 1 / 50), size=200)
    np.testing.assert_array_equal(w, expected)


# ----------------------------------------------------------------------------- intervals

def test_interval_contains_the_point_estimate():
    frames = random_frames(120, seed=11)
    for distance_range in RANGES.values():
        ci = stats.bootstrap_ci(frames, distance_range=distance_range, n_resamples=500, seed=1)
        for key in ("ap", "recall"):
            low, high = ci[f"{key}_ci95"]
            assert 0.0 <= low < ci[key] < high <= 1.0


def test_intervals_are_deterministic_for_a_seed():
    frames = random_frames(40, seed=12)
    a = stats.bootstrap_ci(frames, n_resamples=300, seed=9)
    assert a == stats.bootstrap_ci(frames, n_resamples=300, seed=9)
    assert a["ap_ci95"] != stats.bootstrap_ci(frames, n_resamples=300, seed=10)["ap_ci95"]


def test_more_frames_give_a_narrower_interval():
    frames = random_frames(40, seed=13)
    one = stats.bootstrap_ci(frames, n_resamples=1000, seed=0)
    four = stats.bootstrap_ci(frames * 4, n_resamples=1000, seed=0)
    assert four["ap"] == pytest.approx(one["ap"])  # the same curve, every point counted 4 times
    for key in ("ap_ci95", "recall_ci95"):
        width_one, width_four = np.diff(one[key])[0], np.diff(four[key])[0]
        assert width_four < 0.7 * width_one  # about half (1 / sqrt(4))


def test_no_gt_gives_no_interval():
    frames = [frame([car(10)], [0.9], []), frame([], [], [])]
    ci = stats.bootstrap_ci(frames, n_resamples=100)
    assert ci == {"ap": None, "recall": None, "ap_ci95": None, "recall_ci95": None}


# ----------------------------------------------------------------------------- paired differences

def _detector_pair(n_frames, seed):
    """(good, random) frames on the same GT: good = GT boxes at score 0.9, random = boxes anywhere."""
    rng = np.random.default_rng(seed)
    good, bad = [], []
    for _ in range(n_frames):
        gt = np.array([car(x, y) for x, y in zip(rng.uniform(2, 50, 4), rng.uniform(-15, 15, 4))])
        good.append(FrameEval(gt, np.full(4, 0.9), gt))
        noise = np.array([car(x, y) for x, y in zip(rng.uniform(2, 50, 4), rng.uniform(-15, 15, 4))])
        bad.append(FrameEval(noise, rng.uniform(0.05, 1.0, 4), gt))
    return good, bad


def test_identical_variants_differ_by_zero_and_not_significantly():
    frames = random_frames(50, seed=14)
    d = stats.paired_difference(frames, frames, n_resamples=500)
    assert d == {"diff_ap": 0.0, "diff_ap_ci95": [0.0, 0.0], "significant": False}


def test_a_clearly_better_variant_is_significant():
    good, bad = _detector_pair(30, seed=15)
    d = stats.paired_difference(good, bad, n_resamples=500)
    assert d["diff_ap"] > 0.5 and d["significant"] is True and d["diff_ap_ci95"][0] > 0
    reverse = stats.paired_difference(bad, good, n_resamples=500)
    assert reverse["diff_ap"] == -d["diff_ap"] and reverse["significant"] is True
    assert reverse["diff_ap_ci95"][1] < 0
    off = stats.paired_difference(good, bad, n_resamples=0)
    assert off["diff_ap"] == d["diff_ap"] and off["diff_ap_ci95"] is None and off["significant"] is None


def test_pairing_uses_the_same_frames():
    """A paired interval of a - b is narrower than the unpaired spread when a and b move together."""
    frames = random_frames(60, seed=16)
    shifted = [FrameEval(f.pred_boxes, np.clip(f.pred_scores * 0.99, 0, 1), f.gt_boxes) for f in frames]
    d = stats.paired_difference(frames, shifted, n_resamples=400)
    assert d["diff_ap"] == pytest.approx(0.0, abs=1e-12)  # the same order: the same AP
    ci = stats.bootstrap_ci(frames, n_resamples=400)["ap_ci95"]
    assert np.diff(d["diff_ap_ci95"])[0] < 1e-9 < np.diff(ci)[0]
    with pytest.raises(ValueError):
        stats.paired_difference(frames, frames[:-1])


# ----------------------------------------------------------------------------- summarize / report

KINDS_OF = ("multilane", "intersection", "parking")


def _records(n, seed):
    """Hand-built FrameRecords of every main method: ``coff`` finds the GT, ``ego`` half of it, others noise."""
    rng = np.random.default_rng(seed)
    records = []
    for i in range(n):
        kind = KINDS_OF[i % 2 + 1]  # intersection and parking only: multilane has no frame
        gt = np.array([_car(x, y) for x, y in zip(rng.uniform(3, 24, 3), rng.uniform(-11, 11, 3))])
        dist = np.hypot(gt[:, 0], gt[:, 1])
        stats_ = {"in_range": 3, "counted": 3, "excluded_few_points": 0,
                  "near": int((dist < 20).sum()), "far": int((dist >= 20).sum())}
        r = FrameRecord(f"{kind}_0_000", kind, "vlp16", f"{i:06d}", 1, gt, stats_)
        for m in METHODS:
            noise = np.array([_car(x, y) for x, y in zip(rng.uniform(3, 24, 2), rng.uniform(-11, 11, 2))])
            if m == "coff":
                boxes, scores = np.r_[gt, noise], np.r_[np.full(3, 0.9), rng.uniform(0.05, 0.4, 2)]
            elif m == "ego":
                boxes, scores = np.r_[gt[:1], noise], np.r_[0.8, rng.uniform(0.05, 1.0, 2)]
            else:
                boxes, scores = np.r_[gt[:2], noise], np.r_[rng.uniform(0.3, 1.0, 2), rng.uniform(0.05, 1.0, 2)]
            r.detections[m] = Detections(boxes, scores)
        records.append(r)
    return records


def _run(records):
    variants = [Variant(m, m, FusionConfig()) for m in METHODS]
    return ExperimentRun(records, variants, [], GRID, 1.0, [])


def test_summarize_puts_intervals_beside_ap_and_recall(tmp_path):
    records = _records(24, seed=17)
    cfg = EvalConfig(bootstrap=300, bootstrap_seed=2)
    summary = summarize(_run(records), cfg, FusionConfig(), {"data": "synthetic", "split": "test"})
    assert summary["config"]["eval"]["bootstrap"] == 300 and summary["config"]["eval"]["bootstrap_seed"] == 2
    for m in METHODS:
        for scenario in ("multilane", "intersection", "parking", "all"):
            for b in ("near", "far", "all"):
                block = summary["methods"][m][scenario][b]
                assert list(block) == ["precision", "recall", "recall_ci95", "ap", "ap_ci95", "tp", "fp", "gt"]
                for key in ("ap", "recall"):
                    if block[key] is None:
                        assert block[f"{key}_ci95"] is None
                    else:
                        low, high = block[f"{key}_ci95"]
                        assert low <= block[key] <= high
    # the point values are unchanged
    assert summary["methods"]["coff"]["all"]["all"]["ap"] == evaluate_records(records, "coff", cfg)["all"]["ap"]
    assert summary["methods"]["coff"]["multilane"]["all"]["ap_ci95"] is None  # no frame there
    sig = summary["significance"]
    assert set(sig) == {"multilane", "intersection", "parking", "all"}
    assert len(sig["all"]) == len(METHODS) * (len(METHODS) - 1) // 2
    best = sig["all"]["coff - ego"]
    assert set(best) == {"diff_ap", "diff_ap_ci95", "significant"}
    assert best["significant"] is True and best["diff_ap_ci95"][0] > 0
    assert best["diff_ap"] == pytest.approx(summary["methods"]["coff"]["all"]["all"]["ap"]
                                            - summary["methods"]["ego"]["all"]["all"]["ap"])
    assert sig["multilane"]["coff - ego"] == {"diff_ap": None, "diff_ap_ci95": None, "significant": None}
    # one scenario's interval depends on its own frames only (each subset resampled alone, same seed)
    parking = [r for r in records if r.kind == "parking"]
    alone = stats.bootstrap_ci(metric_frames(parking, "coff"), n_resamples=300, seed=2)
    assert summary["methods"]["coff"]["parking"]["all"]["ap_ci95"] == alone["ap_ci95"]

    # JSON, the printed table and report.md
    doc = json.loads(write_metrics(summary, tmp_path / "metrics.json").read_text())
    assert doc["methods"]["coff"]["all"]["all"]["ap_ci95"] == summary["methods"]["coff"]["all"]["all"]["ap_ci95"]
    assert doc["significance"]["all"]["coff - ego"] == best
    ap, (low, high) = doc["methods"]["coff"]["all"]["all"]["ap"], doc["methods"]["coff"]["all"]["all"]["ap_ci95"]
    assert f"coff={100 * ap:.1f} [{100 * low:.1f}, {100 * high:.1f}]" in main_table(summary)
    assert "coff − ego" in significance_table(summary)
    report = write_report(summary, {}, tmp_path).read_text()
    assert "Differences in AP@0.5 (all ranges), 95 % paired bootstrap" in report
    assert f"{100 * ap:.1f} [" in report


def test_summarize_without_bootstrap_has_null_intervals():
    records = _records(6, seed=18)
    summary = summarize(_run(records), EvalConfig(bootstrap=0), FusionConfig())
    block = summary["methods"]["coff"]["all"]["all"]
    assert block["ap"] is not None and block["ap_ci95"] is None and block["recall_ci95"] is None
    assert summary["significance"]["all"]["coff - ego"]["diff_ap_ci95"] is None
    assert "[" not in main_table(summary).splitlines()[-1]


def test_metrics_json_of_a_real_run_has_intervals(tiny_run):
    _, _, paths, _ = tiny_run
    doc = json.loads(paths["metrics"].read_text())
    for scenarios in doc["methods"].values():
        for bins in scenarios.values():
            for block in bins.values():
                assert "ap_ci95" in block and "recall_ci95" in block
                assert (block["ap_ci95"] is None) == (block["ap"] is None)
    assert "coff - fcooper" in doc["significance"]["all"]
    assert "95 % paired bootstrap" in paths["report"].read_text()
