"""metrics.json cannot change silently: small runs through every stage against a committed golden file.

The golden file (``golden/metrics_small.json``) was written by the evaluation as it stood before
it was split into stages (issue 17), from tiny seeded detectors on hand-built frames.  The runs go
through everything that ``coff demo`` does: the GT rules, the agreement gate, the map density check,
the free-space box filter, a PGD attack, the camera filter with DontCare, the CoFF-trained column,
the Y / X / sender / S studies, bootstrap intervals and the report's summaries.  Only timings are
left out, and the clock of the V2V message is pinned: its header carries the sender's encode time,
whose digits change the measured wire bytes from run to run.  Methods added since the golden file
was written are left out of the runs (:data:`GOLDEN_METHODS`), so that the comparison is of the
same variants.  Regenerate (only for an intended change of a number) with
``COFF_WRITE_GOLDEN=1 .venv/bin/python -m pytest tests/eval/test_golden_metrics.py``.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np
import torch

from coff.channel.perturb import Perturbation
from coff.data.types import AgentObservation, CoopFrame, GroundTruth
from coff.eval.experiments import run_experiments
from coff.eval.protocols import WeightSet, paper_weights
from coff.eval.records import EvalConfig
from coff.eval.report import _json_safe
from coff.eval.summaries import summarize
from coff.fusion.config import FusionConfig
from coff.fusion.defence import DefenceConfig
from coff.geometry.boxes import points_in_boxes, world_to_sensor_boxes
from coff.geometry.camera import CameraView
from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import invert, pose_to_matrix, transform_points
from coff.model.config import ModelConfig
from coff.model.detector import CooperativeDetector

GOLDEN = Path(__file__).parent / "golden" / "metrics_small.json"
GRID = BEVGrid(x_range=(0.0, 25.6), y_range=(-12.8, 12.8), z_range=(-3.0, 1.0), cell=0.8, stride=2)
TIMINGS = ("seconds", "ms_per_sender")  # wall-clock numbers: never equal twice
GOLDEN_METHODS = ("ego", "late", "early", "fcooper", "coff_noenh", "coff")
GOLDEN_S_MODES = ("per_channel", "mean_l2")
# Values computed in float32 (the warp, S) move by ~1e-7 when a summation order changes (the inference
# warp and S of issue #27 blend and sum only the occupied cells); counts, AP and recall do not move at
# all unless a box changes, which moves them by far more than this.
FLOAT_RTOL = 1e-6
# KITTI-like camera along LiDAR +x: u = 621 - 700 y / x, v = 187.5 - 700 z / x, depth = x.
PROJECTION = np.array([[621.0, -700.0, 0.0, 0.0], [187.5, 0.0, -700.0, 0.0], [1.0, 0.0, 0.0, 0.0]])


def _car(x, y, yaw=0.0):
    return [x, y, 0.78, 4.2, 1.8, 1.56, yaw]


def _frame(scenario: str, seed: int, n_senders: int, camera: CameraView | None = None) -> CoopFrame:
    """A receiver at the origin and ``n_senders`` senders; cars are point clusters inside their boxes."""
    rng = np.random.default_rng(seed)
    boxes = np.array([_car(8, -4, 0.1), _car(15, 5, 1.2), _car(23, 8), _car(6, 10), _car(18, -9, 2.0), _car(40, 0)])
    boxes[:, :2] += rng.normal(0, 0.3, (len(boxes), 2))
    seen = np.array([True, True, True, False, True, True])
    poses = [pose_to_matrix([0, 0, 1.8, 0, 0, 0]), pose_to_matrix([10, 3, 1.8, 0, 17, 0]),
             pose_to_matrix([4, -7, 1.8, 0, -40, 0])][:1 + n_senders]
    agents, visibility = [], {}
    for cav_id, pose in enumerate(poses, start=1):
        world = []
        for b in boxes[seen]:
            local = rng.uniform(-0.5, 0.5, (50, 3)) * b[3:6]
            c, s = np.cos(b[6]), np.sin(b[6])
            world.append(np.c_[b[0] + c * local[:, 0] - s * local[:, 1], b[1] + s * local[:, 0] + c * local[:, 1],
                               b[2] + local[:, 2]])
        ground = np.c_[rng.uniform(-5, 30, (300, 2)), np.full(300, -0.05)]
        xyz = np.concatenate(world + [ground])
        sensor = transform_points(np.c_[xyz, rng.uniform(0, 1, len(xyz))].astype(np.float32), invert(pose))
        agents.append(AgentObservation(cav_id, pose, sensor))
        visibility[cav_id] = points_in_boxes(sensor, world_to_sensor_boxes(boxes, pose)).sum(axis=1)
    return CoopFrame(scenario, f"{seed:06d}", agents, GroundTruth(boxes, np.arange(len(boxes)) + 10, visibility),
                     camera=camera)


def _detector(seed: int, bias: float = -3.5) -> CooperativeDetector:
    """A tiny seeded detector; a higher ``bias`` gives it confident boxes of its own (the gate compares them)."""
    torch.manual_seed(seed)
    cfg = ModelConfig(grid=GRID, pfn_channels=8, block1_channels=16, block1_layers=1, block2_channels=16,
                      block2_layers=1, channels=32)
    det = CooperativeDetector(cfg).eval()
    with torch.no_grad():  # empty cells below the cache threshold, occupied ones widely spread
        det.anchor_head.conv_cls.bias.fill_(bias)
        det.anchor_head.conv_cls.weight.mul_(100.0)
    return det


def _frames() -> list[CoopFrame]:
    camera = CameraView(PROJECTION, (1242, 375), np.array([[700.0, 100.0, 900.0, 300.0]]))
    return [_frame("multilane_0_000", 1, 2), _frame("intersection_1_000", 2, 1), _frame("parking_2_000", 3, 2),
            _frame("parking_2_000", 4, 0), _frame("kitti", 5, 0, camera=camera)]


def small_summaries() -> dict:
    """Three small runs: the paper protocol with its studies, per-method weights under a PGD attack, and
    a confident detector whose senders the agreement gate drops (one of two, or all)."""
    torch.set_num_threads(1)
    fusion_cfg, defence = FusionConfig.paper(), DefenceConfig()  # the golden run predates the calibrated defaults
    paper_cfg = EvalConfig(y_values=(1.0, 3.0), x_scales=(0.5,), bootstrap=30)
    paper = paper_weights(_detector(0), trained_detector=_detector(1))
    run = run_experiments(paper, _frames(), fusion_cfg, paper_cfg, progress=False, defence=defence)
    clean = Perturbation()
    paper_summary = summarize(run, paper_cfg, fusion_cfg, {"data": "synthetic", "split": "test",
                                                           "perturbation": clean.to_dict(),
                                                           "defence": dataclasses.asdict(defence),
                                                           "attack_targets": clean.targets()})
    detectors = {"ego": _detector(0), "early": _detector(2), "fcooper": _detector(3), "coff": _detector(1)}
    method_key = {"ego": "ego", "late": "ego", "early": "early", "fcooper": "fcooper", "coff_noenh": "fcooper",
                  "coff": "coff"}
    per_method = WeightSet(detectors, method_key, {}, "per-method")
    attack_cfg = EvalConfig(sensitivity=False, senders_study=False, bootstrap=20)
    pgd = Perturbation(attack="pgd", pgd_steps=2)
    frames = _frames()[:3]
    run = run_experiments(per_method, frames, fusion_cfg, attack_cfg, progress=False, perturbation=pgd,
                          defence=defence)
    targets = {"fake_boxes": {f"{f.scenario}/{f.timestamp}": [_car(15, 5, 1.2)] for f in frames},
               "erased_boxes": {f"{frames[0].scenario}/{frames[0].timestamp}": [_car(8, -4, 0.1)]}}
    attack_summary = summarize(run, attack_cfg, fusion_cfg, {"data": "synthetic", "split": "test",
                                                             "perturbation": pgd.to_dict(),
                                                             "defence": dataclasses.asdict(defence),
                                                             "attack_targets": targets})
    gate_cfg = EvalConfig(sensitivity=False, senders_study=False, bootstrap=10)
    frames = [_frame(f"multilane_{k}_000", seed, n) for k, (seed, n) in enumerate(((1, 2), (2, 1), (3, 2), (6, 2), (7, 1)))]
    run = run_experiments(paper_weights(_detector(0, bias=-1.2)), frames, fusion_cfg, gate_cfg, progress=False,
                          defence=defence)
    gate_summary = summarize(run, gate_cfg, fusion_cfg, {"data": "synthetic", "split": "test",
                                                         "perturbation": clean.to_dict(),
                                                         "defence": dataclasses.asdict(defence)})
    return without_timings(_json_safe({"paper": paper_summary, "per_method_pgd": attack_summary,
                                       "gate": gate_summary}))


def without_timings(doc):
    """``doc`` without its wall-clock fields (:data:`TIMINGS`), recursively."""
    if isinstance(doc, dict):
        return {k: without_timings(v) for k, v in doc.items() if k not in TIMINGS}
    if isinstance(doc, list):
        return [without_timings(v) for v in doc]
    return doc


def differences(got, want, path: str = "") -> list[str]:
    """Where two JSON documents differ; floats to FLOAT_RTOL relative (the same numbers, computed again)."""
    if isinstance(want, dict) and isinstance(got, dict):
        out = [f"{path}/{k}: missing" for k in want if k not in got]
        out += [f"{path}/{k}: unexpected" for k in got if k not in want]
        return out + [d for k in want if k in got for d in differences(got[k], want[k], f"{path}/{k}")]
    if isinstance(want, list) and isinstance(got, list):
        if len(got) != len(want):
            return [f"{path}: {len(got)} items, golden {len(want)}"]
        return [d for k, (g, w) in enumerate(zip(got, want)) for d in differences(g, w, f"{path}[{k}]")]
    if isinstance(want, float) and isinstance(got, (int, float)) and not isinstance(got, bool):
        return [] if math.isclose(got, want, rel_tol=FLOAT_RTOL, abs_tol=1e-12) else [f"{path}: {got!r} != golden {want!r}"]
    return [] if got == want and type(got) is type(want) else [f"{path}: {got!r} != golden {want!r}"]


def test_differences_can_fail():
    assert differences({"a": [1, 0.5]}, {"a": [1, 0.5]}) == []
    assert differences({"a": [1, 0.5001]}, {"a": [1, 0.5]}) == ["/a[1]: 0.5001 != golden 0.5"]
    assert differences({"a": 1}, {"a": 1, "b": None}) == ["/b: missing"]
    assert differences({"seconds": 3.0, "x": {"ms_per_sender": 1.0}}, {}) == ["/seconds: unexpected", "/x: unexpected"]
    assert without_timings({"seconds": 3.0, "x": {"ms_per_sender": 1.0, "n": 2}}) == {"x": {"n": 2}}


class _PinnedClock:
    """``time`` as coff.v2v.message sees it: a constant clock (encode time 0 us, one send time)."""

    @staticmethod
    def perf_counter() -> float:
        return 0.0

    @staticmethod
    def time_ns() -> int:
        return 1_700_000_000_000_000_000


def test_metrics_equal_the_golden_file(one_thread, monkeypatch):
    from coff.eval.protocols import build_variants
    from coff.v2v import message

    monkeypatch.setattr(message, "time", _PinnedClock)
    monkeypatch.setitem(build_variants.__globals__, "METHODS", GOLDEN_METHODS)
    monkeypatch.setitem(build_variants.__globals__, "S_MODES", GOLDEN_S_MODES)
    got = small_summaries()
    if os.environ.get("COFF_WRITE_GOLDEN"):
        GOLDEN.parent.mkdir(exist_ok=True)
        GOLDEN.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
    want = json.loads(GOLDEN.read_text())
    # the runs exercised what they are for: the defence worked, the attack and the camera had frames
    channel = want["per_method_pgd"]["channel"]
    assert channel["perturbation"]["attack"] == "pgd" and channel["methods"]
    assert want["paper"]["counts"]["other"]["frames"] == 1 and "coff_trained" in want["paper"]["methods"]
    assert want["gate"]["counts"]["all"]["senders"] == {"0": 1, "1": 2, "2": 2}  # gated: 8 senders -> 6
    found = differences(got, want)
    assert not found, f"{len(found)} numbers differ from {GOLDEN.name}:\n" + "\n".join(found[:40])
