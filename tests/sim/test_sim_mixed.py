"""Mixed sensors: the receiver keeps ``lidar``, the senders scan with ``sender_lidar``; nothing else moves."""
import dataclasses

import numpy as np
import pytest
import yaml

from coff.sim.lidar import LidarModel
from coff.sim.simulate import SimConfig, build_scenario, prepare, render_frame, simulate_scenario

BASE = SimConfig(scenario="intersection", lidar="vlp16", n_senders=2, n_frames=2, seed=13, split="test")
# Ring checks need beams where the model puts them: the clean world has no per-unit calibration
# jitter and no motion during the sweep (the realistic one moves points off their ring).
CLEAN = dataclasses.replace(BASE, world="clean")


@pytest.fixture(scope="module")
def pair():
    """(one-LiDAR frames, VLP-16 receiver + HDL-64 senders frames) of the same seed."""
    mixed = dataclasses.replace(BASE, sender_lidar="hdl64")
    return list(simulate_scenario(BASE)), list(simulate_scenario(mixed))


@pytest.fixture(scope="module")
def clean_pair():
    mixed = dataclasses.replace(CLEAN, sender_lidar="hdl64")
    return list(simulate_scenario(CLEAN)), list(simulate_scenario(mixed))


def rings(points: np.ndarray, model: LidarModel) -> np.ndarray:
    """The beam (index into the model's elevations) of each point, after checking it lies on one."""
    elevation = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    gap = np.abs(elevation[:, None] - model.elevations_deg[None])
    assert gap.min(axis=1).max() < 0.02, "a point off every beam of the model"
    return gap.argmin(axis=1)


def test_receiver_cloud_pose_and_gt_are_bit_identical(pair):
    plain, mixed = pair
    for a, b in zip(plain, mixed):
        assert (a.scenario, a.timestamp) == (b.scenario, b.timestamp)
        assert [s.cav_id for s in a.agents] == [s.cav_id for s in b.agents]
        assert a.receiver.points.tobytes() == b.receiver.points.tobytes()
        mounts = LidarModel.load("hdl64").mount_height - LidarModel.load("vlp16").mount_height
        for x, y in zip(a.agents, b.agents):  # same layout and traffic: every agent where it was
            assert x.pose[:2].tobytes() == y.pose[:2].tobytes() and x.speed == y.speed
            expected = 0.0 if x is a.receiver else mounts  # only the senders' mount heights differ
            assert y.pose[2, 3] - x.pose[2, 3] == pytest.approx(expected, abs=1e-9)
        assert a.gt.boxes.tobytes() == b.gt.boxes.tobytes()
        assert a.gt.ids.tobytes() == b.gt.ids.tobytes() and a.gt.kinds == b.gt.kinds
        rid = a.receiver.cav_id
        np.testing.assert_array_equal(a.gt.visibility[rid], b.gt.visibility[rid])


def test_senders_scan_with_the_sender_lidar(clean_pair):
    plain, mixed = clean_pair
    vlp16, hdl64 = LidarModel.load("vlp16"), LidarModel.load("hdl64")
    for a, b in zip(plain, mixed):
        assert len(np.unique(rings(a.receiver.points, vlp16))) <= 16
        assert len(np.unique(rings(b.receiver.points, vlp16))) <= 16
        for x, y in zip(a.senders, b.senders):
            assert len(y.points) > 2.5 * len(x.points), (len(x.points), len(y.points))
            assert len(np.unique(rings(x.points, vlp16))) <= 16
            assert len(np.unique(rings(y.points, hdl64))) >= 48  # nearly all 64 beams hit something
            # The senders' visibility counts come from their HDL-64 scans.
            assert b.gt.visibility[y.cav_id].sum() > a.gt.visibility[x.cav_id].sum()


def test_reverse_mix_hdl64_receiver_vlp16_senders():
    plain = SimConfig(scenario="multilane", lidar="hdl64", n_senders=1, n_frames=1, seed=4, world="clean")
    mixed = dataclasses.replace(plain, sender_lidar="vlp16")
    scene = build_scenario(plain)
    assert [v.size.tobytes() for v in scene.vehicles] == [v.size.tobytes() for v in build_scenario(mixed).vehicles]
    a, _ = render_frame(prepare(plain), 0)
    b, _ = render_frame(prepare(mixed), 0)  # sender grid built from the config
    assert a.receiver.points.tobytes() == b.receiver.points.tobytes()
    assert len(b.senders[0].points) < len(a.senders[0].points) / 2.5
    assert len(np.unique(rings(b.senders[0].points, LidarModel.load("vlp16")))) <= 16


def test_mount_heights_follow_each_model_unless_overridden(tmp_path):
    low = LidarModel.load("hdl32").to_dict() | {"name": "low32", "mount_height": 1.7}
    path = tmp_path / "low32.yaml"
    path.write_text(yaml.safe_dump(low))
    cfg = SimConfig(scenario="parking", lidar="vlp16", sender_lidar=str(path), n_senders=1, n_frames=1, seed=2,
                    world="clean")  # flat ground: the pose's z is the mount height
    assert cfg.agent_lidar(0) is cfg.lidar_model and cfg.agent_lidar(1) is cfg.sender_lidar_model
    frame = next(simulate_scenario(cfg))
    assert frame.receiver.pose[2, 3] == pytest.approx(1.8) and frame.senders[0].pose[2, 3] == pytest.approx(1.7)
    # The layout caps roofs by the receiver's LiDAR only, so it is that of the one-LiDAR config.
    plain = next(simulate_scenario(dataclasses.replace(cfg, sender_lidar=None)))
    assert plain.gt.boxes.tobytes() == frame.gt.boxes.tobytes()
    forced = dataclasses.replace(cfg, mount_height=2.0, dropout=0.0)
    assert forced.lidar_model.mount_height == forced.sender_lidar_model.mount_height == 2.0
    assert forced.sender_lidar_model.dropout == 0.0 and forced.sender_lidar_model.name == "low32"
    with pytest.raises(ValueError, match="unknown LiDAR"):
        SimConfig(sender_lidar="hdl128")


def test_settings_record_both_lidars_and_unset_adds_no_key(tmp_path):
    plain = BASE.settings()
    assert "sender_lidar" not in plain["config"] and "sender_lidar_model" not in plain
    assert list(plain) == ["simulator", "version", "frame_rate_hz", "config", "lidar_model", "ground_truth"]
    mixed = dataclasses.replace(BASE, sender_lidar="hdl64").settings()
    assert mixed["config"]["sender_lidar"] == "hdl64" and mixed["config"]["lidar"] == "vlp16"
    assert mixed["lidar_model"]["name"] == "vlp16" and mixed["sender_lidar_model"]["name"] == "hdl64"
    assert {k: v for k, v in mixed["config"].items() if k != "sender_lidar"} == plain["config"]
    path = tmp_path / "sim.yaml"
    path.write_text(yaml.safe_dump(mixed["config"]))
    assert SimConfig.from_yaml(path).settings() == mixed


def test_cli_sender_lidar_flag(tmp_path):
    from coff.cli import main
    from coff.data.opv2v import OPV2VDataset, read_protocol
    args = ["simulate", "--scenario", "multilane", "--senders", "1", "--frames", "1", "--seed", "6"]
    assert main([*args, "--out", str(tmp_path / "plain")]) == 0
    assert main([*args, "--sender-lidar", "hdl64", "--out", str(tmp_path / "mixed")]) == 0
    protocol = read_protocol(tmp_path / "mixed", "train", "multilane_6_000")
    assert protocol["config"]["sender_lidar"] == "hdl64" and protocol["sender_lidar_model"]["name"] == "hdl64"
    assert protocol["lidar_model"]["name"] == "vlp16"
    assert "sender_lidar_model" not in read_protocol(tmp_path / "plain", "train", "multilane_6_000")
    (a,), (b,) = list(OPV2VDataset(tmp_path / "plain", "train")), list(OPV2VDataset(tmp_path / "mixed", "train"))
    np.testing.assert_array_equal(a.receiver.points, b.receiver.points)
    assert len(b.senders[0].points) > 2.5 * len(a.senders[0].points)
