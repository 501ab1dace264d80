"""A tiny end-to-end evaluation: metrics.json schema, the numbers on hand-built records, figures."""
import json
import math

import numpy as np
import pytest
import torch

from coff.data.types import AgentObservation, CoopFrame, Detections, GroundTruth
from coff.eval import plots
from coff.eval.encoding import encode_frame
from coff.eval.experiments import run_experiments
from coff.eval.ground_truth import counted_gt
from coff.eval.ranges import detected_ranges
from coff.eval.received import selected_senders
from coff.eval.records import EvalConfig, FrameRecord, evaluate_records
from coff.eval.report import main_table, write_outputs
from coff.eval.summaries import improvement_pct, per_frame_improvement, s_distribution, summarize
from coff.fusion.config import S_MODES, FusionConfig
from coff.fusion.pipeline import METHODS
from coff.geometry.boxes import points_in_boxes, world_to_sensor_boxes
from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import invert, pose_to_matrix, transform_points
from coff.model.config import ModelConfig
from coff.model.detector import CooperativeDetector

GRID = BEVGrid(x_range=(0.0, 25.6), y_range=(-12.8, 12.8), z_range=(-3.0, 1.0), cell=0.8, stride=2)
BLOCK_KEYS = {"precision", "recall", "recall_ci95", "ap", "ap_ci95", "tp", "fp", "gt"}


def _car(x, y, yaw=0.0):
    return [x, y, 0.78, 4.2, 1.8, 1.56, yaw]


def synthetic_frame(scenario: str, timestamp: str, seed: int) -> CoopFrame:
    """Receiver at the origin and one sender 10 m ahead; cars are point clusters inside their boxes."""
    rng = np.random.default_rng(seed)
    world_boxes = np.array([_car(8, -4, 0.1), _car(15, 5, 1.2), _car(23, 8), _car(6, 10), _car(40, 0)])
    seen = [True, True, True, False, True]  # the car at (6, 10) gets no point from anyone
    poses = [pose_to_matrix([0, 0, 1.8, 0, 0, 0]), pose_to_matrix([10, 3, 1.8, 0, 17, 0])]
    agents, visibility = [], {}
    for cav_id, pose in zip((1, 2), poses):
        local = np.stack([rng.uniform(-0.5, 0.5, (60, 3)) * np.array(b[3:6]) for b in world_boxes[seen]])
        world = []
        for b, pts in zip(world_boxes[seen], local):
            c, s = np.cos(b[6]), np.sin(b[6])
            world.append(np.c_[b[0] + c * pts[:, 0] - s * pts[:, 1], b[1] + s * pts[:, 0] + c * pts[:, 1], b[2] + pts[:, 2]])
        ground = np.c_[rng.uniform(-5, 30, (300, 2)), np.full(300, -0.05)]  # just below the boxes
        xyz = np.concatenate(world + [ground])
        sensor = transform_points(np.c_[xyz, rng.uniform(0, 1, len(xyz))].astype(np.float32), invert(pose))
        agents.append(AgentObservation(cav_id, pose, sensor))
        visibility[cav_id] = points_in_boxes(sensor, world_to_sensor_boxes(world_boxes, pose)).sum(axis=1)
    return CoopFrame(scenario, timestamp, agents, GroundTruth(world_boxes, np.arange(5) + 10, visibility))


@pytest.fixture(scope="module")
def detector():
    torch.manual_seed(0)
    cfg = ModelConfig(grid=GRID, pfn_channels=8, block1_channels=16, block1_layers=1, block2_channels=16,
                      block2_layers=1, channels=32)
    det = CooperativeDetector(cfg).eval()
    # Empty background (features exactly 0) scores sigmoid(-3.5) < the 0.05 cache threshold, while
    # occupied cells get widely spread scores: a few hundred boxes, some above 0.5, at random init.
    with torch.no_grad():
        det.anchor_head.conv_cls.bias.fill_(-3.5)
        det.anchor_head.conv_cls.weight.mul_(100.0)
    return det


@pytest.fixture(scope="module")
def tiny_run(detector, tmp_path_factory):
    frames = [synthetic_frame("intersection_0_000", "000068", 1), synthetic_frame("parking_0_000", "000068", 2)]
    cfg = EvalConfig(y_values=(1.0, 3.0), x_scales=(0.5,))
    fusion_cfg = FusionConfig()
    run = run_experiments(detector, frames, fusion_cfg, cfg, progress=False)
    summary = summarize(run, cfg, fusion_cfg, {"data": "synthetic", "split": "test"})
    out = tmp_path_factory.mktemp("report")
    paths = write_outputs(run, summary, cfg, out)
    return run, summary, paths, out


def test_metrics_json_schema(tiny_run):
    _, _, paths, _ = tiny_run
    doc = json.loads(paths["metrics"].read_text(), parse_constant=lambda c: pytest.fail(f"{c} in metrics.json"))
    assert {"config", "methods", "bandwidth_bytes"} <= set(doc)
    assert set(doc["methods"]) == set(METHODS)  # no CoFF-trained weights given: that column is skipped
    for method, scenarios in doc["methods"].items():
        assert set(scenarios) == {"multilane", "intersection", "parking", "all"}
        for scenario, bins in scenarios.items():
            assert set(bins) == {"near", "far", "all"}
            for block in bins.values():
                assert set(block) == BLOCK_KEYS
                assert block["tp"] + block["fp"] >= 0 and isinstance(block["gt"], int)
    # no multilane frame: counts are zero and rates are null, not NaN
    assert doc["methods"]["coff"]["multilane"]["all"] == {"precision": None, "recall": None, "recall_ci95": None,
                                                          "ap": None, "ap_ci95": None, "tp": 0, "fp": 0, "gt": 0}
    overall = doc["methods"]["fcooper"]["all"]["all"]
    low, high = overall["ap_ci95"]
    assert low <= overall["ap"] <= high
    assert set(doc["bandwidth_bytes"]) == set(METHODS)
    assert doc["bandwidth_bytes"]["ego"] == 0
    assert doc["config"]["iou_threshold"] == 0.5 and doc["config"]["score_threshold"] == 0.5
    assert any("coff_trained" in n for n in doc["config"]["notes"])


def test_gt_counts_follow_the_filter(tiny_run):
    _, summary, _, _ = tiny_run
    counts = summary["counts"]
    # per frame: 5 cars, the one at 40 m is out of range, the one at (6, 10) has no point
    assert counts["all"]["in_range"] == 8 and counts["all"]["counted"] == 6
    assert counts["all"]["excluded_few_points"] == 2
    assert counts["all"]["near"] == 4 and counts["all"]["far"] == 2  # (23, 8) is 24.3 m away
    for method in METHODS:
        assert summary["methods"][method]["all"]["all"]["gt"] == 6
        assert summary["methods"][method]["intersection"]["all"]["gt"] == 3


def test_bandwidth_matches_the_frames(tiny_run, detector):
    run, summary, _, _ = tiny_run
    frame = synthetic_frame("intersection_0_000", "000068", 1)
    assert run.records[0].payload_bytes["early"] == len(frame.agents[1].points) * 16
    h, w = GRID.map_shape
    assert summary["bandwidth"]["encodings"]["dense32"] == 32 * h * w * 4
    assert summary["bandwidth_bytes"]["early"] == np.mean([r.payload_bytes["early"] for r in run.records])
    # one sender per frame: a sender's message is the whole frame's payload
    assert summary["bandwidth"]["per_sender_message"]["early"] == summary["bandwidth_bytes"]["early"]
    assert summary["bandwidth"]["per_sender_message"]["map dense32"] == 32 * h * w * 4


def test_variants_and_studies_are_recorded(tiny_run):
    run, summary, _, _ = tiny_run
    names = set(run.records[0].detections)
    assert {"coff_y1", "coff_y3", "coff_per_channel", "fcooper_s1", "coff_s1", "coff_t1x0.5"} <= names
    assert "coff_s2" not in names  # one sender only
    assert set(summary["sensitivity"]["y"]) == {"Y=1", "Y=3"}
    assert set(summary["s_distribution"]) == {"mean_l2", "per_channel", "relative"}  # every S reading
    assert summary["s_distribution"]["per_channel"]["S"]["n"] == 2 * 32  # one S per channel, per frame
    # Y = 1 is CoFF without enhancement: identical detections
    for r in run.records:
        np.testing.assert_array_equal(r.detections["coff_y1"].boxes, r.detections["coff_noenh"].boxes)


def test_figures_are_non_empty_pngs(tiny_run):
    _, _, paths, out = tiny_run
    pngs = [p for k, p in paths.items() if k not in ("metrics", "report")]
    expected = {"cdf_improvement", "cdf_gain_points", "cdf_range", "pr_curves", "by_distance", "thresholds", "bandwidth",
                "sensitivity_y", "s_distribution", "bev_intersection", "heatmap_parking"}
    assert expected <= set(paths)
    for p in pngs:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, p
    report = paths["report"].read_text()
    for p in pngs:
        assert p.relative_to(out).as_posix() in report
    assert "most likely **recall**" in report


def test_main_table_lists_rows_and_methods(tiny_run):
    _, summary, _, _ = tiny_run
    text = main_table(summary)
    assert "intersection" in text and "parking" in text and "multilane" not in text
    for method in METHODS:
        assert method in text


def _record(kind, gt, dets: dict) -> FrameRecord:
    r = FrameRecord(f"{kind}_0_000", kind, "vlp16", "000068", 1, np.asarray(gt, float).reshape(-1, 7), {})
    r.detections = {k: Detections(np.asarray(b, float).reshape(-1, 7), s) for k, (b, s) in dets.items()}
    return r


def test_s_distribution_comes_from_the_shipped_weights_only(detector):
    frames = [synthetic_frame("intersection_0_000", "000068", 1)]
    cfg, fusion_cfg = EvalConfig(sensitivity=False, senders_study=False), FusionConfig()
    run = run_experiments(detector, frames, fusion_cfg, cfg, trained_detector=detector, progress=False)
    assert "coff_trained" in run.records[0].detections
    sd = s_distribution(run.records, run, fusion_cfg)
    assert sd["relative"]["variant"] == "coff" and sd["mean_l2"]["variant"] == "coff_mean_l2"  # the default S runs as "coff"
    assert sd["per_channel"]["variant"] == "coff_per_channel"


def test_improvement_and_range_on_hand_built_records():
    near = [_car(10, 0), _car(12, 5)]
    far = [_car(30, 0), _car(45, 3)]
    gt = near + far
    # ego finds one near car; coff finds both near and one far; fcooper finds both near
    rec = _record("intersection", gt, {"ego": (near[:1], [0.9]), "fcooper": (near, [0.9, 0.8]),
                                       "coff": (near + far[:1], [0.9, 0.8, 0.7])})
    cfg = EvalConfig()
    blocks = evaluate_records([rec], "coff", cfg)
    assert blocks["near"]["recall"] == 1.0 and blocks["far"]["recall"] == 0.5
    assert blocks["all"]["tp"] == 3 and blocks["all"]["fp"] == 0 and blocks["all"]["gt"] == 4
    imp = per_frame_improvement([rec], "coff", cfg)
    assert imp["near"] == [100.0]  # recall 1.0 vs 0.5
    assert imp["far"] == []  # ego finds no far car: relative improvement undefined, frame left out
    ranges = np.sort(detected_ranges([rec], "coff", cfg))
    np.testing.assert_allclose(ranges, [10.0, math.hypot(12, 5), 30.0])
    assert improvement_pct(0.75, 0.5) == 50.0 and improvement_pct(0.5, 0.0) is None


def test_counted_gt_uses_the_clouds_when_visibility_is_missing():
    frame = synthetic_frame("parking_0_000", "000068", 3)
    frame.gt.visibility = {}
    boxes, stats = counted_gt(frame, GRID, EvalConfig(min_points=1))
    assert stats["counted"] == 3 and stats["in_range"] == 4
    _, stats_all = counted_gt(frame, GRID, EvalConfig(min_points=0))
    assert stats_all["counted"] == 4


def test_plot_helpers_write_pngs(tmp_path):
    paths = [
        plots.plot_cdfs({"near": {"coff": np.arange(10.0), "fcooper": []}}, "x", tmp_path / "a.png"),
        plots.plot_pr_curves({"coff": (np.array([1.0, 0.5]), np.array([0.1, 0.6]))}, tmp_path / "b.png"),
        plots.plot_heatmaps({"receiver": np.random.default_rng(0).random(GRID.map_shape)}, GRID, tmp_path / "c.png",
                            overlap=np.pad(np.ones((4, 4), bool), ((2, 10), (3, 9)))),
    ]
    for p in paths:
        assert p.read_bytes()[:4] == b"\x89PNG" and p.stat().st_size > 3000


def test_calibration_on_cached_maps(detector, tmp_path):
    from coff.eval.calibrate import Decision, cache_frames, calibrate, write_calibration

    frames = [synthetic_frame("intersection_0_000", "000068", 1), synthetic_frame("parking_0_000", "000070", 4)]
    cfg, fusion_cfg = EvalConfig(), FusionConfig()
    cached = cache_frames(detector, frames, fusion_cfg, cfg, progress=False)
    # the cell-sparse cache rebuilds the encoder's maps exactly
    for frame, c in zip(frames, cached):
        expected = encode_frame(detector, frame, selected_senders(frame, fusion_cfg), fusion_cfg).own_maps()
        assert torch.equal(c.maps(), expected)
    grid = {"y": (1.0, 3.0), "c1": (0.8,)}
    # these candidates leave t1 / t2 at the paper's, where X cannot decide on two senders: nothing is chosen
    strict = calibrate(detector, cached, cached, fusion_cfg, cfg, rounds=1, candidates=grid, progress=False)
    assert not strict.decision["calibrated"]["holds"] and strict.search.best == strict.search.history[0][0]
    assert strict.validate["calibrated"] == strict.validate["paper"]
    result = calibrate(detector, cached, cached, fusion_cfg, cfg, rounds=1, candidates=grid, progress=False,
                       decision=Decision(max_branch_share=1.0, min_x_spread=0.0))
    assert len(result.search.history) == 4  # start + 3 candidates
    assert result.validate["calibrated"] == max(score for _, score in result.search.history)
    assert result.validate["calibrated"] >= result.validate["paper"]
    assert set(result.test) == {"ego", "fcooper", "paper", "calibrated"}
    loaded = FusionConfig.from_yaml(write_calibration(result, tmp_path / "calib.yaml"))
    assert (loaded.y, loaded.c1) == (result.search.best["y"], result.search.best["c1"])


def test_report_header_says_in_words_which_weights_ran_each_method(tiny_run, tmp_path):
    import copy

    from coff.eval.report import write_report

    _, summary, _, _ = tiny_run
    summary = copy.deepcopy(summary)
    summary["config"].update({
        "protocol": "per-method", "method_weights": {"ego": "ego", "late": "ego", "coff": "coff"},
        "weights": {"ego": {"source": "ego", "model_id": "pillars-1", "align": "features", "split": "backbone"},
                    "coff": {"source": "runs/coff", "model_id": "pillars-2", "align": "points", "split": "extractor"}},
        "perturbation": {"pose_noise": [0.4, 0.4], "pose_bias": [0.0, 0.0], "delay_ms": 100.0, "drop": 0.0,
                         "attack": None, "seed": 3},
        "defence": {"enabled": False}})
    head = write_report(summary, {}, tmp_path).read_text().split("## Which ground truth counts")[0]
    assert "{'" not in head and "Protocol `per-method`: every method runs on weights trained with its own" in head
    assert "| `late` | `ego` | `pillars-1` | features | backbone |" in head
    assert "| `coff` | `runs/coff` | `pillars-2` | points | extractor |" in head
    assert "Channel: pose noise σ 0.4 m / 0.4°, delay 100 ms (seed 3). Receiver's defence: off." in head
    assert "BEV IoU ≥ 0.5, confidence ≥ 0.5" in head and "every score ≥ 0.05" in head
    summary["config"].pop("weights")
    assert "Protocol `per-method`" in write_report(summary, {}, tmp_path).read_text()  # no table, no failure
