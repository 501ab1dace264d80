"""OPV2V writer/reader: exact round trip, GT merging, and documented handling of bad input."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import yaml

from coff.data.errors import DataError
from coff.data.opv2v import OPV2VDataset, read_agent, read_protocol, write_frame, write_protocol
from coff.data.types import AgentObservation, CoopFrame, GroundTruth
from coff.geometry.transforms import pose_to_matrix


def synthetic_frame(rng: np.random.Generator, cav_ids=(12, 5, 40), n_objects=6, timestamp="000068",
                    scenario="town01") -> CoopFrame:
    """Random agents (some with roll/pitch) and random world boxes; CAVs are GT objects too."""
    agents = []
    for cav_id in cav_ids:
        pose = pose_to_matrix([*rng.uniform(-80, 80, 2), 1.9, rng.uniform(-3, 3), rng.uniform(-180, 180),
                               rng.uniform(-3, 3)])
        points = rng.normal(scale=20, size=(int(rng.integers(50, 300)), 4)).astype(np.float32)
        points[:, 3] = rng.uniform(0, 1, len(points))
        agents.append(AgentObservation(cav_id=cav_id, pose=pose, points=points, speed=float(rng.uniform(0, 60)),
                                       true_pose=pose_to_matrix([*rng.uniform(-80, 80, 2), 0.0, 0.0,
                                                                 rng.uniform(-180, 180), 0.0])))
    ids = np.array(sorted([*cav_ids, *rng.choice(np.arange(100, 1000), n_objects, replace=False)]))
    boxes = np.column_stack([rng.uniform(-80, 80, (len(ids), 2)), rng.uniform(-1, 2, len(ids)),
                             rng.uniform(3, 6, len(ids)), rng.uniform(1.5, 2.5, len(ids)),
                             rng.uniform(1.4, 3, len(ids)), rng.uniform(-np.pi, np.pi, len(ids))])
    visibility = {c: rng.integers(0, 50, len(ids)) for c in cav_ids}
    kinds = [str(k) for k in rng.choice(["car", "van", "truck"], len(ids))]
    gt = GroundTruth(boxes=boxes, ids=ids, visibility=visibility, kinds=kinds)
    return CoopFrame(scenario=scenario, timestamp=timestamp, agents=agents, gt=gt)


def test_round_trip_points_boxes_poses(tmp_path):
    rng = np.random.default_rng(0)
    frames = [synthetic_frame(rng, timestamp=t) for t in ("000068", "000070")]
    for f in frames:
        write_frame(tmp_path, "train", f)
    dataset = OPV2VDataset(tmp_path, "train")
    assert dataset.scenarios() == ["town01"] and dataset.timestamps("town01") == ["000068", "000070"]
    assert len(dataset) == 2
    for original, back in zip(frames, dataset):
        assert [a.cav_id for a in back.agents] == [12, 40, 5]  # OpenCOOD: folder names in string order
        by_id = {a.cav_id: a for a in original.agents}
        for agent in back.agents:
            src = by_id[agent.cav_id]
            assert np.array_equal(agent.points[:, :3], src.points[:, :3])
            quantised = (np.round(src.points[:, 3].astype(np.float64) * 255) / 255).astype(np.float32)
            assert np.array_equal(agent.points[:, 3], quantised)
            np.testing.assert_allclose(agent.pose, src.pose, atol=1e-9, rtol=0)
            np.testing.assert_allclose(agent.true_pose, src.true_pose, atol=1e-9, rtol=0)
            assert agent.speed == src.speed
        assert np.array_equal(back.gt.ids, original.gt.ids)
        np.testing.assert_allclose(back.gt.boxes, original.gt.boxes, atol=1e-9, rtol=0)
        assert back.gt.kinds == original.gt.kinds
        assert set(back.gt.visibility) == set(original.gt.visibility)
        for cav_id, counts in original.gt.visibility.items():
            assert np.array_equal(back.gt.visibility[cav_id], counts)


def test_yaml_lists_what_the_agent_sees_but_not_itself(tmp_path):
    frame = synthetic_frame(np.random.default_rng(1))
    frame.gt.visibility[12][np.isin(frame.gt.ids, [5, 40])] = 3  # cav 12 sees both other CAVs
    write_frame(tmp_path, "test", frame)
    params = yaml.safe_load((tmp_path / "test/town01/12/000068.yaml").read_text())
    seen = {int(o) for o, n in zip(frame.gt.ids, frame.gt.visibility[12]) if n > 0 and o != 12}
    assert set(params["vehicles"]) == seen and {5, 40} <= seen
    assert len(params["lidar_pose"]) == 6 and not any(k.startswith("coff_") for k in params)


def test_single_agent_keeps_its_own_box(tmp_path):
    frame = synthetic_frame(np.random.default_rng(2), cav_ids=(7,))
    write_frame(tmp_path, "test", frame)
    back = OPV2VDataset(tmp_path, "test")[0]
    assert np.array_equal(back.gt.ids, frame.gt.ids)


def test_receiver_entry_wins_on_duplicate_ids(tmp_path):
    frame = synthetic_frame(np.random.default_rng(3), cav_ids=(1, 2))
    for counts in frame.gt.visibility.values():
        counts[:] = 1  # both list every object
    write_frame(tmp_path, "test", frame)
    (tmp_path / "test/town01/coff_gt_000068.yaml").unlink()  # the GT then comes from the agents' lists
    sender_yaml = tmp_path / "test/town01/2/000068.yaml"
    params = yaml.safe_load(sender_yaml.read_text())
    oid = next(k for k in params["vehicles"] if k != 1)
    params["vehicles"][oid]["location"][0] += 100.0  # the sender disagrees about one object
    sender_yaml.write_text(yaml.safe_dump(params))
    back = OPV2VDataset(tmp_path, "test")[0]
    k = list(back.gt.ids).index(oid)
    np.testing.assert_allclose(back.gt.boxes[k], frame.gt.boxes[list(frame.gt.ids).index(oid)], atol=1e-9)


def test_v2v4real_matrix_pose_is_accepted(tmp_path):
    frame = synthetic_frame(np.random.default_rng(4), cav_ids=(0, 1))
    write_frame(tmp_path, "test", frame)
    path = tmp_path / "test/town01/1/000068.yaml"
    params = yaml.safe_load(path.read_text())
    params["lidar_pose"] = frame.agents[1].pose.tolist()
    path.write_text(yaml.safe_dump(params))
    agent, _ = read_agent(path.with_suffix(".pcd"), path)
    assert np.array_equal(agent.pose, frame.agents[1].pose)


def test_mismatched_timestamps_are_skipped_with_a_warning(tmp_path):
    rng = np.random.default_rng(5)
    for t in ("000068", "000070"):
        write_frame(tmp_path, "test", synthetic_frame(rng, cav_ids=(1, 2), timestamp=t))
    (tmp_path / "test/town01/2/000070.pcd").unlink()  # cav 2 lacks one pcd
    lonely = synthetic_frame(rng, cav_ids=(1,), timestamp="000072")
    write_frame(tmp_path, "test", lonely)  # only cav 1 has 000072
    with pytest.warns(UserWarning, match=r"skipped 5 files") as record:
        dataset = OPV2VDataset(tmp_path, "test")
    message = str(record[0].message)
    for name in ("1/000070.pcd", "1/000070.yaml", "1/000072.pcd", "1/000072.yaml", "2/000070.yaml"):
        assert name in message
    assert dataset.timestamps("town01") == ["000068"] and len(dataset) == 1


def test_missing_yaml_keys_name_the_key(tmp_path):
    write_frame(tmp_path, "test", synthetic_frame(np.random.default_rng(6), cav_ids=(1, 2)))
    path = tmp_path / "test/town01/1/000068.yaml"
    params = yaml.safe_load(path.read_text())
    broken = dict(params)
    del broken["lidar_pose"]
    path.write_text(yaml.safe_dump(broken))
    with pytest.raises(DataError, match=r"1/000068\.yaml \[lidar_pose\]: missing"):
        read_agent(path.with_suffix(".pcd"), path)
    broken = dict(params)
    oid = next(iter(broken["vehicles"]))
    del broken["vehicles"][oid]["extent"]
    path.write_text(yaml.safe_dump(broken))
    with pytest.raises(DataError, match=rf"\[vehicles\.{oid}\.extent\]: missing"):
        OPV2VDataset(tmp_path, "test")[0]
    path.write_text("vehicles: {}\nlidar_pose: [1, 2, 3]\n")
    with pytest.raises(DataError, match=r"\[lidar_pose\]: bad pose"):
        read_agent(path.with_suffix(".pcd"), path)


def test_skip_mode_drops_a_bad_sender(tmp_path):
    write_frame(tmp_path, "test", synthetic_frame(np.random.default_rng(7), cav_ids=(1, 2, 3)))
    (tmp_path / "test/town01/3/000068.pcd").write_bytes(b"VERSION 0.7\nFIELDS x y z\n")
    with pytest.raises(DataError, match=r"3/000068\.pcd"):
        OPV2VDataset(tmp_path, "test")[0]
    with pytest.warns(UserWarning, match=r"dropped sender 3"):
        frame = OPV2VDataset(tmp_path, "test", on_error="skip")[0]
    assert [a.cav_id for a in frame.agents] == [1, 2]
    assert 3 in frame.gt.ids  # the GT still comes from every CAV's vehicles list


def test_empty_cloud_gives_agent_with_no_points(tmp_path):
    frame = synthetic_frame(np.random.default_rng(8), cav_ids=(1, 2))
    frame.agents[1].points = np.zeros((0, 4), np.float32)
    write_frame(tmp_path, "test", frame)
    with pytest.warns(UserWarning, match=r"2/000068\.pcd: empty point cloud"):
        back = OPV2VDataset(tmp_path, "test")[0]
    assert back.agents[1].points.shape == (0, 4)


def test_max_senders_keeps_the_nearest(tmp_path):
    agents = [AgentObservation(cav_id=c, pose=pose_to_matrix([x, 0, 0, 0, 0, 0]), points=np.zeros((1, 4)))
              for c, x in ((1, 0.0), (2, 50.0), (3, 10.0), (4, 30.0))]
    gt = GroundTruth(boxes=np.zeros((0, 7)), ids=np.zeros(0))
    write_frame(tmp_path, "test", CoopFrame("s", "000001", agents, gt))
    assert [a.cav_id for a in OPV2VDataset(tmp_path, "test", max_senders=2)[0].agents] == [1, 3, 4]
    assert [a.cav_id for a in OPV2VDataset(tmp_path, "test", max_senders=0)[0].agents] == [1]


def test_protocol_round_trip(tmp_path):
    settings = {"lidar": {"channels": np.int64(32), "range": np.float32(120.0)}, "seed": 3, "layout": ("a", "b")}
    write_protocol(tmp_path, "train", "s1", settings)
    assert read_protocol(tmp_path, "train", "s1") == {"lidar": {"channels": 32, "range": 120.0}, "seed": 3,
                                                        "layout": ["a", "b"]}
    assert read_protocol(tmp_path, "train", "nope") == {}


def test_frames_without_visibility_or_kinds(tmp_path):
    frame = synthetic_frame(np.random.default_rng(9), cav_ids=(1, 2))
    frame.gt = GroundTruth(boxes=frame.gt.boxes, ids=frame.gt.ids)
    write_frame(tmp_path, "test", frame)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        back = OPV2VDataset(tmp_path, "test")[0]
    assert back.gt.visibility == {} and back.gt.kinds is None
