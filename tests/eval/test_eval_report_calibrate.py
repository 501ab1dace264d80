"""Coordinate search picks the best candidate; the calibration YAML loads as a FusionConfig."""
import math

import numpy as np

from coff.eval.calibrate import (CalibrationResult, Decision, SearchResult, candidate_grid,
                                 coordinate_search, valid_constants, write_calibration)
from coff.fusion.config import PAPER_CONSTANTS, FusionConfig

START = dict(PAPER_CONSTANTS)


def _peaked(target: dict):
    calls = []

    def objective(params):
        calls.append(dict(params))
        return -sum((params[k] - v) ** 2 for k, v in target.items())
    return objective, calls


def test_search_finds_the_constructed_optimum():
    target = {"t1": 0.05, "t2": 0.4, "c1": 2.0, "c2": 1.0, "x_max": 2.7, "y": 3.0}
    candidates = {"t1": (0.05, 0.15, 0.3), "t2": (0.2, 0.3, 0.4), "c1": (0.8, 1.2, 2.0), "c2": (1.0, 1.5),
                  "x_max": (1.8, 2.7), "y": (1.0, 2.0, 3.0, 5.0)}
    objective, calls = _peaked(target)
    result = coordinate_search(objective, START, candidates, rounds=3, is_valid=valid_constants)
    assert result.best == target
    assert result.score == 0.0
    # memoised: no parameter set is scored twice
    keys = [tuple(sorted(c.items())) for c in calls]
    assert len(keys) == len(set(keys))
    assert result.history[0] == (START, objective(START))


def test_ties_keep_the_start_and_invalid_candidates_are_never_scored():
    objective, calls = _peaked({})  # flat: every candidate ties
    result = coordinate_search(objective, START, {"t1": (0.5, 0.05), "c1": (0.9,)}, is_valid=valid_constants)
    assert result.best == START
    assert all(c["t1"] <= c["t2"] for c in calls)  # t1 = 0.5 > t2 = 0.3 is invalid
    assert {c["t1"] for c in calls} == {0.15, 0.05}


def test_coordinate_search_improves_one_axis_at_a_time():
    # best c1 depends on y: with y = 1, c1 = 1 is best; with y = 3, c1 = 3.  Starting at y = 1,
    # start (c1 2, y 1) scores -9; round 1 picks c1 = 1 (-8) then y = 3 (-4); round 2 moves c1 to 3 (0).
    def objective(p):
        return -(p["c1"] - p["y"]) ** 2 - 2 * (p["y"] - 3) ** 2
    start = {**START, "c1": 2.0, "y": 1.0}
    one = coordinate_search(objective, start, {"c1": (1.0, 3.0), "y": (1.0, 3.0)}, rounds=1)
    two = coordinate_search(objective, start, {"c1": (1.0, 3.0), "y": (1.0, 3.0)}, rounds=2)
    assert (one.best["c1"], one.best["y"]) == (1.0, 3.0)
    assert (two.best["c1"], two.best["y"]) == (3.0, 3.0)
    assert one.score == -4.0 and two.score == 0.0


def test_nan_scores_never_win():
    def objective(p):
        return math.nan if p["c1"] == 2.0 else -abs(p["c1"] - 2.0)
    result = coordinate_search(objective, START, {"c1": (2.0, 1.5)})
    assert result.best["c1"] == 1.5


def test_decision_measures_branches_and_spread_by_hand():
    s, shares = np.array([0.1] * 5 + [0.5] * 5), np.full(10, 0.5)
    rule = {**START, "t1": 0.3, "t2": 0.3, "c1": 1.2, "x_max": 1.5}
    measured = Decision().measure(rule, s, shares)
    assert measured["branches"] == [0.5, 0.0, 0.5]
    # X = 0.1 / 0.5 + 1.2 = 1.4 for half the senders, x_max = 1.5 for the rest: p10 1.4, p90 1.5
    assert math.isclose(measured["x_p10"], 1.4) and math.isclose(measured["x_p90"], 1.5)
    assert not Decision(min_x_spread=0.2).holds(measured) and Decision(min_x_spread=0.05).holds(measured)
    wide = Decision().measure({**rule, "x_max": 1.8}, s, shares)
    assert math.isclose(wide["x_spread"], 0.4) and Decision().holds(wide)
    everyone_high = Decision().measure({**rule, "t1": 0.05, "t2": 0.05}, s, shares)  # every S >= t2: X constant
    assert everyone_high["branches"] == [0.0, 0.0, 1.0] and not Decision().holds(everyone_high)
    assert Decision(max_branch_share=1.0, min_x_spread=0.0).holds(everyone_high)  # the limits off


def test_a_start_the_rule_rejects_loses_to_any_valid_candidate():
    objective = lambda p: 1.0 - abs(p["c1"] - 1.2)  # the start (c1 1.2) scores best of all
    result = coordinate_search(objective, START, {"c1": (0.8, 1.0)}, is_valid=lambda p: p["c1"] != 1.2)
    assert result.best["c1"] == 1.0 and result.history[0] == (START, 1.0)  # recorded, then replaced


def test_threshold_candidates_follow_the_observed_s():
    s = np.linspace(2.0, 12.0, 101)  # an encoder whose S never reaches the paper's 0.15 / 0.3 scale
    grid = candidate_grid(s, START)
    for q in (2.0 + 10 * 0.1, 2.0 + 10 * 0.5, 2.0 + 10 * 0.9):
        assert any(abs(v - q) < 1e-6 for v in grid["t1"])
    assert 0.15 in grid["t1"] and 0.3 in grid["t2"]
    assert grid["y"][0] == 1.0


def test_written_yaml_is_a_fusion_config(tmp_path):
    calibrated = FusionConfig.paper(s_mode="per_channel", t1=0.01, t2=0.02, c1=1.0, c2=1.8, x_max=2.2, y=3.0)
    result = CalibrationResult(calibrated, SearchResult({}, 0.5, [({}, 0.4)]), {"paper": 0.4, "calibrated": 0.5},
                               {"paper": {"all": {"ap": float("nan")}}}, {"n": 3})
    path = write_calibration(result, tmp_path / "calib.yaml")
    loaded = FusionConfig.from_yaml(path)
    assert loaded == calibrated
    assert "null" in path.read_text()  # NaN written as null, not .nan


def test_defaults_are_the_shipped_calibration_and_the_paper_config_is_the_papers():
    """FusionConfig()'s X / Y constants are `coff calibrate`'s record, not numbers typed twice."""
    from pathlib import Path

    import yaml

    root = Path(__file__).resolve().parents[2]
    record = yaml.safe_load((root / "docs/training/calib_coff_relative.yaml").read_text())["calibration"]
    default = FusionConfig()
    assert default.s_mode == record["s_mode"] == "relative"
    assert {k: getattr(default, k) for k in record["calibrated"]} == record["calibrated"]
    assert record["paper"] == PAPER_CONSTANTS
    paper = FusionConfig.from_yaml(root / "coff/configs/fusion_paper.yaml")
    assert paper == FusionConfig.paper() and paper.s_mode == "mean_l2" and paper.x_max == 1.8
