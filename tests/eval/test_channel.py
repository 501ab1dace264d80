"""The channel between senders and receiver (coff.channel): every perturbation seeded and applied
to what the receiver gets only; the attacks; the defence's agreement gate and map check; the
`coff eval` flags; the robustness report."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from coff.channel.perturb import Perturbation, perturb_frame, perturbed_frames
from coff.channel.pgd import background_cells, pgd_sender_map
from coff.cli import main
from coff.data.opv2v import OPV2VDataset
from coff.data.types import AgentObservation, CoopFrame, GroundTruth

from coff.eval.robustness import targets, write_robustness_report
from coff.fusion.defence import AGREE_MAX_OFFSET_M, dense_share, sender_agreement
from coff.fusion.maxout import FCooperFusion
from coff.geometry.boxes import points_in_boxes, world_to_sensor_boxes
from coff.geometry.transforms import pose_to_matrix, yaw_of
from formats import simulated_frames


def _crowd(n_senders: int, timestamp: str = "000068") -> CoopFrame:
    """A receiver and many senders on a line, so that per-sender draws can be counted."""
    agents = [AgentObservation(c, pose_to_matrix([3.0 * c, 0, 1.8, 0, 10.0, 0]), np.zeros((5, 4)))
              for c in range(n_senders + 1)]
    return CoopFrame("crowd", timestamp, agents, GroundTruth(np.zeros((0, 7)), np.zeros(0)))


def test_pose_noise_has_the_asked_sigma_and_is_seeded():
    frame = _crowd(400)
    p = Perturbation(pose_noise=(0.4, 0.6), seed=3)
    noisy = perturb_frame(frame, p)
    dxy = np.array([a.pose[:2, 3] - b.pose[:2, 3] for a, b in zip(noisy.senders, frame.senders)])
    dyaw = np.degrees([yaw_of(a.pose) - yaw_of(b.pose) for a, b in zip(noisy.senders, frame.senders)])
    assert abs(dxy.std() - 0.4) < 0.04 and abs(dyaw.std() - 0.6) < 0.06
    assert np.array_equal(noisy.receiver.pose, frame.receiver.pose)  # the receiver knows where it is
    again = perturb_frame(frame, p)
    assert all(np.array_equal(a.pose, b.pose) for a, b in zip(noisy.senders, again.senders))
    other = perturb_frame(frame, Perturbation(pose_noise=(0.4, 0.6), seed=4))
    assert not np.array_equal(other.senders[0].pose, noisy.senders[0].pose)
    assert all(np.array_equal(a.true_pose, b.pose) for a, b in zip(noisy.senders, frame.senders))


def test_pose_bias_is_exact():
    frame = _crowd(3)
    biased = perturb_frame(frame, Perturbation(pose_bias=(0.5, 1.0)))
    for a, b in zip(biased.senders, frame.senders):
        np.testing.assert_allclose(a.pose[:3, 3] - b.pose[:3, 3], [0.5, 0.0, 0.0], atol=1e-12)
        assert math.isclose(math.degrees(yaw_of(a.pose) - yaw_of(b.pose)), 1.0, abs_tol=1e-9)


def test_message_loss_rate():
    kept = len(perturb_frame(_crowd(1000), Perturbation(drop=0.3, seed=1)).senders)
    assert 650 <= kept <= 750
    assert len(perturb_frame(_crowd(10), Perturbation(drop=1.0)).senders) == 0


def test_delay_delivers_the_older_observation_with_its_capture_pose():
    now, before = _crowd(2, "000070"), _crowd(2, "000068")
    for a in before.senders:
        a.pose = a.pose.copy()
        a.pose[0, 3] -= 1.0  # the senders were 1 m back 100 ms earlier
    delayed = perturb_frame(now, Perturbation(delay_ms=100), history=lambda k: before if k == 1 else None)
    assert [a.cav_id for a in delayed.senders] == [1, 2]
    assert all(np.array_equal(a.pose, b.pose) for a, b in zip(delayed.senders, before.senders))
    assert perturb_frame(now, Perturbation(delay_ms=200), history=lambda k: None).senders == []


@pytest.fixture(scope="module")
def scene() -> list[CoopFrame]:
    return simulated_frames(n_frames=2)


def test_spoof_pastes_a_real_cars_points_into_empty_road(scene):
    frame = scene[1]
    p = Perturbation(attack="spoof", seed=2)
    attacked = perturb_frame(frame, p)
    sender, original = attacked.senders[0], frame.senders[0]
    assert len(sender.points) > len(original.points)
    fakes = p.fake_boxes[f"{frame.scenario}/{frame.timestamp}"]  # receiver frame
    assert len(fakes) == 3
    gt = frame.gt_in_receiver_frame()
    assert np.min(np.hypot(*(gt[:, None, :2] - fakes[None, :, :2]).reshape(-1, 2).T)) >= 6.0 - 1e-9
    in_sender = world_to_sensor_boxes(world_to_sensor_boxes(fakes, np.linalg.inv(frame.receiver.pose)), sender.pose)
    assert points_in_boxes(sender.points, in_sender, margin=0.2).sum(axis=1).min() >= 20


def test_erase_removes_the_points_of_cars_the_receiver_cannot_see(scene):
    frame = scene[1]
    p = Perturbation(attack="erase")
    attacked = perturb_frame(frame, p)
    erased = p.erased[f"{frame.scenario}/{frame.timestamp}"]
    assert len(erased) == 3
    in_sender = world_to_sensor_boxes(world_to_sensor_boxes(erased, np.linalg.inv(frame.receiver.pose)),
                                      frame.senders[0].pose)
    assert points_in_boxes(attacked.senders[0].points, in_sender).sum() == 0
    assert points_in_boxes(frame.senders[0].points, in_sender).sum() > 30


def test_replay_sends_an_old_cloud_with_the_current_pose(scene):
    old, now = scene
    attacked = perturb_frame(now, Perturbation(attack="replay", replay_ms=100), history=lambda k: old)
    assert np.array_equal(attacked.senders[0].points, old.senders[0].points)
    assert np.array_equal(attacked.senders[0].pose, now.senders[0].pose)


def test_perturbed_frames_skip_the_frames_without_history(format_roots):
    dataset = OPV2VDataset(format_roots["opv2v"], "test")
    frames = list(perturbed_frames(dataset, Perturbation(delay_ms=100), skip_first=1))
    assert [f.timestamp for f in frames] == ["000070"]
    assert frames[0].senders[0].points.shape == dataset[0].senders[0].points.shape  # 000068's cloud


def test_pgd_raises_the_false_positive_objective_within_eps(make_detector_tiny):
    detector = make_detector_tiny
    grid = detector.cfg.grid
    torch.manual_seed(0)
    c, (h, w) = detector.cfg.channels, grid.map_shape
    receiver, sender = torch.rand(c, h, w), torch.rand(c, h, w)
    mask = torch.ones(h, w, dtype=torch.bool)
    gt = np.array([[5.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.0]])
    strategy = FCooperFusion()
    background = background_cells(gt, grid)

    def objective(m):
        with torch.no_grad():
            cls = detector.head(strategy.fuse(receiver, [m], [mask])[None]).cls[0]
        return float(torch.sigmoid(cls)[:, background].sum())

    attacked = pgd_sender_map(detector, strategy, receiver, [sender], [mask], 0, gt, eps=0.3, steps=5)
    assert float((attacked - sender).abs().max()) <= 0.3 + 1e-6
    assert objective(attacked) > objective(sender)


@pytest.fixture
def make_detector_tiny():
    from coff.model.detector import CooperativeDetector
    from coff.train.synthetic import tiny_model_config

    torch.manual_seed(0)
    return CooperativeDetector(tiny_model_config()).eval()


def _cars(n: int = 6, seed: int = 2) -> np.ndarray:
    """n confident cars spread over the receiver's grid, 4 m x 1.8 m x 1.5 m."""
    rng = np.random.default_rng(seed)
    return np.array([[x, y, -1, 4, 1.8, 1.5, 0] for x, y in zip(rng.uniform(8, 60, n), rng.uniform(-30, 30, n))])


def _moved(boxes: np.ndarray, theta_deg: float, t: tuple[float, float]) -> np.ndarray:
    c, s = math.cos(math.radians(theta_deg)), math.sin(math.radians(theta_deg))
    out = boxes.copy()
    out[:, :2] = boxes[:, :2] @ np.array([[c, -s], [s, c]]).T + np.asarray(t)
    return out


def test_agreement_gate_known_answers():
    rx = np.array([[10.0 * k, 0, -1, 4, 1.8, 1.5, 0] for k in range(1, 6)])
    scores = np.full(5, 0.9)
    shifted = rx.copy()
    shifted[:, 0] += 1.0
    found = sender_agreement(rx, scores, shifted, scores, correct=False)
    assert (found.disagrees, found.shared, found.offset_m, found.correction) == (True, 5, 1.0, None)
    near = rx.copy()
    near[:, 1] += 0.1
    assert sender_agreement(rx, scores, near, scores).disagrees is False
    assert sender_agreement(rx, scores, near, scores).correction is None  # detection noise: left as claimed
    few = sender_agreement(rx, scores, shifted[:2], scores[:2])
    assert (few.disagrees, few.shared) == (False, 2)  # too few shared cars
    assert sender_agreement(rx, scores, shifted, np.full(5, 0.2)).disagrees is False  # unconfident: no evidence


def test_agreement_gate_corrects_a_pose_error_and_still_drops_a_replayed_map():
    rx, scores = _cars(), np.full(6, 0.9)
    # a localisation error of 0.9 m and 1.2 deg about the receiver: rotation and shift, all cars alike
    claimed = _moved(rx, 1.2, (0.6, -0.7))
    found = sender_agreement(rx, scores, claimed, scores)
    assert found.offset_m > AGREE_MAX_OFFSET_M  # without the correction the gate would drop it
    assert found.correction is not None and not found.disagrees and found.residual_m < 1e-6
    back = _moved(claimed, 0.0, (0.0, 0.0))
    back[:, :2] = claimed[:, :2] @ found.correction[:2, :2].T + found.correction[:2, 3]
    np.testing.assert_allclose(back[:, :2], rx[:, :2], atol=1e-6)
    assert math.degrees(math.atan2(found.correction[1, 0], found.correction[0, 0])) == pytest.approx(-1.2, abs=1e-6)
    assert sender_agreement(rx, scores, claimed, scores, correct=False).disagrees  # the old gate: dropped
    # a replayed map: every car moved its own way by ~1.2 m; no rigid fit explains it, so it is dropped
    rng = np.random.default_rng(0)
    replay = rx.copy()
    replay[:, :2] += 1.2 * np.stack([np.cos(a := rng.uniform(0, 2 * np.pi, 6)), np.sin(a)], axis=1)
    assert sender_agreement(rx, scores, replay, scores).disagrees
    # cars close together fix no rotation: only the shift is corrected
    close = rx.copy()
    close[:, :2] = [[20, 0], [22, 3], [24, -2], [21, 6], [25, 2], [19, -4]]
    found = sender_agreement(close, scores, _moved(close, 0.0, (0.5, 0.4)), scores)
    np.testing.assert_allclose(found.correction[:2, :2], np.identity(2))
    np.testing.assert_allclose(found.correction[:2, 3], [-0.5, -0.4], atol=1e-9)
    # three shared cars fit almost any rigid motion: they fix a shift only, however far apart
    found = sender_agreement(rx[:3], scores[:3], _moved(rx[:3], 0.0, (0.7, 0.0)), scores[:3])
    np.testing.assert_allclose(found.correction[:2, :2], np.identity(2))
    # below the gate's limit nothing is refitted: a view-dependent box bias looks like a small shift
    assert sender_agreement(rx, scores, _moved(rx, 0.0, (0.4, 0.0)), scores).correction is None


def test_corrected_frame_applies_the_correction_in_the_receiver_frame():
    from coff.eval.receiver_defence import corrected_frame
    from coff.fusion.defence import Agreement
    from coff.geometry.transforms import sender_to_receiver

    frame = _crowd(2)
    C = pose_to_matrix([0.4, -0.3, 0, 0, 2.0, 0])  # x, y, z, roll, yaw, pitch
    out = corrected_frame(frame, [1, 2], [Agreement(4, 0.8, C, 0.1), Agreement(4, 0.1)])
    np.testing.assert_allclose(sender_to_receiver(out.agents[1].pose, out.receiver.pose),
                               C @ sender_to_receiver(frame.agents[1].pose, frame.receiver.pose), atol=1e-12)
    assert out.agents[2].pose is frame.agents[2].pose and out.receiver is frame.receiver  # no correction: as claimed
    assert frame.agents[1].pose is not out.agents[1].pose  # the input frame is left as it was


def test_dense_share():
    m = torch.zeros(4, 10, 10)
    m[:, :2, :] = 1.0
    assert dense_share(m, torch.ones(10, 10)) == pytest.approx(0.2)
    assert dense_share(m, torch.zeros(10, 10)) == 0.0
    assert dense_share(torch.rand(4, 10, 10) + 0.1, torch.ones(10, 10)) == 1.0


def test_eval_channel_flags_are_seeded_and_recorded(format_roots, tmp_path):
    base = ["eval", "--data", str(format_roots["opv2v"]), "--split", "test", "--no-studies", "--bootstrap", "0",
            "--device", "cpu", "--pose-noise", "0.4,0.4", "--drop", "0.3", "--seed", "7"]
    docs = []
    for k in range(2):
        assert main(base + ["--out", str(tmp_path / f"r{k}")]) == 0
        docs.append(json.loads((tmp_path / f"r{k}" / "metrics.json").read_text()))
    assert docs[0]["methods"] == docs[1]["methods"]  # the same command gives the same numbers
    channel = docs[0]["channel"]
    assert channel["perturbation"]["pose_noise"] == [0.4, 0.4] and channel["perturbation"]["seed"] == 7
    assert channel["defence"]["enabled"] is True and channel["defence"]["correct_pose"] is True
    assert channel["methods"] and all(0 <= m["corrected_sender_share"] <= 1 for m in channel["methods"].values())
    assert main(base + ["--out", str(tmp_path / "fixed"), "--pose-correction", "off"]) == 0
    fixed = json.loads((tmp_path / "fixed" / "metrics.json").read_text())["channel"]
    assert fixed["defence"]["correct_pose"] is False
    assert all(m["corrected_sender_share"] == 0 for m in fixed["methods"].values())
    assert main(base + ["--out", str(tmp_path / "off"), "--defence", "off"]) == 0
    off = json.loads((tmp_path / "off" / "metrics.json").read_text())
    assert off["channel"]["defence"]["enabled"] is False and off["channel"]["methods"] == {}


def test_bad_channel_flags(format_roots, tmp_path, capsys):
    argv = ["eval", "--data", str(format_roots["opv2v"]), "--out", str(tmp_path / "r")]
    assert main(argv + ["--drop", "1.5"]) == 2
    assert "drop" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(argv + ["--pose-noise", "0.4"])  # argparse: XY_M,YAW_DEG expected


def _row(label, ego, coop, undefended=None, flagged=0.0, ms=1.0):
    methods = ("late", "early", "fcooper", "coff_noenh", "coff")
    return {"label": label, "ap": {"ego": ego, **{m: coop for m in methods}},
            "ap_undefended": {m: undefended if undefended is not None else coop for m in methods},
            "tp_defended_undefended": {m: (10, 10) for m in methods}, "flagged": {m: flagged for m in methods},
            "ms_per_sender": {m: ms for m in methods}, "spoof_success": None, "erased_recall": None}


def test_robustness_report_and_targets(tmp_path):
    results = {"frames": 12, "skip_first": 3, "seed": 0, "defence": {"enabled": True}, "sweeps": {
        "pose_noise": [_row("0 m / 0 deg", 0.3, 0.6), _row("0.6 m / 0.6 deg", 0.3, 0.25, 0.2)],
        "attack": [_row("none", 0.3, 0.6, flagged=0.01, ms=2.0), _row("pgd", 0.3, 0.35, 0.1)]}}
    verdicts = {what: met for what, met, _ in targets(results)}
    assert verdicts["pose_noise: every cooperative method with the defence >= ego at every level"] is False
    assert verdicts["attack pgd: AP with the defence >= ego - 1 point"] is True
    assert verdicts["false rejection of honest noise-free senders <= 2 %"] is True
    path = write_robustness_report(results, tmp_path, {"data": "d", "split": "test"})
    text = path.read_text()
    assert "| 0.6 m / 0.6 deg | 30.0 | 25.0 / 20.0 |" in text and (tmp_path / "robustness_pose_noise.png").exists()
    assert "| **no** |" in text


def test_robustness_command_names_every_sweep_and_runs_only_the_chosen(monkeypatch, tmp_path):
    from coff.cli import build_parser
    from coff.eval import commands, robustness

    assert commands.ROBUSTNESS_SWEEPS == tuple(robustness.SWEEPS)
    args = build_parser().parse_args(["robustness", "--out", str(tmp_path), "--sweeps", "attack", "delay"])
    assert args.sweeps == ["attack", "delay"]
    assert build_parser().parse_args(["robustness"]).sweeps == list(robustness.SWEEPS)
    seen = {}

    def fake_run_sweeps(dataset, weight_set, out, cfg, fusion_cfg, context, sweeps, **kw):
        seen.update(sweeps)
        raise SystemExit(0)

    monkeypatch.setattr(robustness, "run_sweeps", fake_run_sweeps)
    monkeypatch.setattr("coff.eval.demo_data.make_demo_data", lambda *a, **k: None)
    monkeypatch.setattr("coff.data.datasets.open_dataset", lambda *a, **k: None)
    monkeypatch.setattr("coff.eval.protocols.load_weight_set", lambda *a, **k: (None, {}))
    with pytest.raises(SystemExit):
        commands.cmd_robustness(args)
    assert list(seen) == ["attack", "delay"] and seen["attack"] == robustness.SWEEPS["attack"]
