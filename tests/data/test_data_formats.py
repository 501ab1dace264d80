"""Real dataset conventions: OpenCOOD's receiver, V2V4Real's encoding and frames, V2XSet's roadside
units, what the writer lists per agent, and layout detection (fixtures in tests/conftest.py)."""
from __future__ import annotations

import shutil

import numpy as np
import pytest
import yaml

from coff.data.datasets import open_dataset
from coff.data.errors import DataError
from coff.data.kitti import KittiDataset
from coff.data.opv2v import GT_FILE, OPV2VDataset, opencood_cav_order, write_frame
from coff.data.types import AgentObservation, CoopFrame, GroundTruth
from coff.geometry.transforms import pose_to_matrix
from formats import SCENARIO, simulated_frames


def _frame(cav_ids, n_objects=0) -> CoopFrame:
    agents = [AgentObservation(c, pose_to_matrix([3.0 * k, 0, 1.8, 0, 0, 0]), np.zeros((1, 4)))
              for k, c in enumerate(cav_ids)]
    return CoopFrame("s", "000001", agents, GroundTruth(np.zeros((n_objects, 7)), np.arange(n_objects)))


def _sort_rows(boxes: np.ndarray) -> np.ndarray:
    key = np.round(boxes[:, :2], 3)  # transforms move centres by ~1e-12: sort on rounded x, then y
    return boxes[np.lexsort((key[:, 1], key[:, 0]))]


def test_opencood_order_is_string_order_with_roadside_units_last():
    assert opencood_cav_order(["99", "164", "166"]) == ["164", "166", "99"]
    assert opencood_cav_order(["-1", "5", "12"]) == ["12", "5", "-1"]
    assert opencood_cav_order(["-2", "-1"]) == ["-1", "-2"]  # only roadside units: the first one receives


def test_dataset_receiver_is_opencoods_and_ego_overrides(tmp_path):
    write_frame(tmp_path, "test", _frame((99, 164, 166)))
    assert [a.cav_id for a in OPV2VDataset(tmp_path, "test")[0].agents] == [164, 166, 99]
    assert [a.cav_id for a in OPV2VDataset(tmp_path, "test", ego=99)[0].agents] == [99, 164, 166]
    with pytest.raises(ValueError, match="--ego 7"), pytest.warns(UserWarning, match="no cav folder 7"):
        OPV2VDataset(tmp_path, "test", ego=7)


def test_folders_that_are_not_cav_ids_are_named_in_a_warning(tmp_path):
    write_frame(tmp_path, "test", _frame((1, 2)))
    (tmp_path / "test/s/camera_front").mkdir()
    with pytest.warns(UserWarning, match=r"ignored 1 folders .*camera_front"):
        dataset = OPV2VDataset(tmp_path, "test")
    assert dataset.cav_ids("s") == [1, 2]


def test_writer_lists_per_agent_only_what_it_sees(tmp_path):
    frame = simulated_frames(n_frames=1)[0]
    write_frame(tmp_path, "test", frame)
    for agent in frame.agents:
        listed = yaml.safe_load((tmp_path / "test" / SCENARIO / str(agent.cav_id) / f"{frame.timestamp}.yaml")
                                .read_text())["vehicles"]
        seen = frame.gt.visibility[agent.cav_id]
        expected = {int(o) for o, n in zip(frame.gt.ids, seen) if n > 0 and o != agent.cav_id}
        assert set(listed) == expected and 0 < len(expected) < len(frame.gt.ids)
    full = yaml.safe_load((tmp_path / "test" / SCENARIO / GT_FILE.format(timestamp=frame.timestamp)).read_text())
    assert set(full["vehicles"]) == set(frame.gt.ids.tolist())
    back = OPV2VDataset(tmp_path, "test")[0]
    assert np.array_equal(back.gt.ids, frame.gt.ids)
    np.testing.assert_allclose(back.gt.boxes, frame.gt.boxes, atol=1e-9)
    for cav_id, counts in frame.gt.visibility.items():
        assert np.array_equal(back.gt.visibility[cav_id], counts)


def test_without_coff_gt_file_the_gt_is_the_union_of_what_agents_list(tmp_path):
    frame = simulated_frames(n_frames=1)[0]
    write_frame(tmp_path, "test", frame)
    (tmp_path / "test" / SCENARIO / GT_FILE.format(timestamp=frame.timestamp)).unlink()  # as real OPV2V
    back = OPV2VDataset(tmp_path, "test")[0]
    seen = (np.stack(list(frame.gt.visibility.values())) > 0).any(axis=0)
    assert np.array_equal(back.gt.ids, frame.gt.ids[seen]) and back.gt.visibility == {}


# ----------------------------------------------------------------------------------- V2V4Real

def test_v2v4real_files_are_in_the_real_encoding(format_roots):
    text = next((format_roots["v2v4real"] / "test" / SCENARIO / "0").glob("*.yaml")).read_text()
    assert "!!python/object/apply:numpy._core.multiarray.scalar" in text
    assert "!!python/object/apply:numpy._core.multiarray._reconstruct" in text  # true_ego_pos, an ndarray


@pytest.mark.parametrize("numpy_path", ["numpy._core.multiarray", "numpy.core.multiarray"])
def test_v2v4real_vehicles_come_from_each_lidar_frame_deduplicated_by_ass_id(format_roots, tmp_path, numpy_path):
    root = tmp_path / "v2v4real"
    shutil.copytree(format_roots["v2v4real"], root)
    for path in root.rglob("*.yaml"):  # numpy 1 wrote numpy.core, numpy 2 numpy._core
        path.write_text(path.read_text().replace("numpy._core.multiarray", numpy_path))
    original = simulated_frames()[0]
    frame = open_dataset(root, "test")[0]
    assert [a.cav_id for a in frame.agents] == [0, 1]
    for agent, src in zip(frame.agents, original.agents):
        np.testing.assert_array_equal(agent.pose, src.pose)
        np.testing.assert_array_equal(agent.true_pose, src.pose)
    seen = (np.stack([original.gt.visibility[a.cav_id] for a in original.agents]) > 0)
    listed = seen.copy()
    for k, agent in enumerate(original.agents):  # a vehicle never lists itself
        listed[k] &= original.gt.ids != agent.cav_id
    expected = original.gt.boxes[listed.any(axis=0)]
    assert len(frame.gt.boxes) == len(expected)  # each car once, the pedestrian dropped
    np.testing.assert_allclose(_sort_rows(frame.gt.boxes), _sort_rows(expected), atol=1e-6)
    assert set(frame.gt.kinds) == {"car"} and len(set(frame.gt.ids.tolist())) == len(frame.gt.ids)


def test_v2v4real_unassociated_ids_of_two_vehicles_do_not_collide(format_roots):
    frame = open_dataset(format_roots["v2v4real"], "test")[0]
    per_vehicle = [yaml.load(p.read_text(), Loader=yaml.UnsafeLoader)  # our own fixture: safe to unpickle here
                   for p in sorted((format_roots["v2v4real"] / "test" / SCENARIO).glob("*/000068.yaml"))]
    assert set(per_vehicle[0]["vehicles"]) & set(per_vehicle[1]["vehicles"])  # both use ids 0, 1, ...
    cars = [sum(1 for e in doc["vehicles"].values() if e["obj_type"] == "Car") for doc in per_vehicle]
    shared = sum(1 for e in per_vehicle[0]["vehicles"].values() if e["ass_id"] >= 0)
    assert len(frame.gt.ids) == cars[0] + cars[1] - shared


def test_hostile_v2v4real_yaml_is_refused_naming_file_and_key(format_roots, tmp_path):
    root = tmp_path / "v2v4real"
    shutil.copytree(format_roots["v2v4real"], root)
    path = root / "test" / SCENARIO / "1" / "000068.yaml"
    marker = tmp_path / "ran"
    doc = path.read_text().replace("ego_speed: !!python/object/apply:numpy._core.multiarray.scalar",
                                   f"ego_speed: !!python/object/apply:os.system ['touch {marker}']\nunused: "
                                   "!!python/object/apply:numpy._core.multiarray.scalar", 1)
    assert doc != path.read_text()
    path.write_text(doc)
    with pytest.raises(DataError, match=r"1/000068\.yaml \[ego_speed\]"):
        open_dataset(root, "test")[0]
    assert not marker.exists()


def test_v2v4real_flavour_can_be_forced(format_roots):
    auto = open_dataset(format_roots["v2v4real"], "test")[0]
    forced = open_dataset(format_roots["v2v4real"], "test", format="v2v4real")[0]
    np.testing.assert_array_equal(auto.gt.boxes, forced.gt.boxes)
    as_world = open_dataset(format_roots["v2v4real"], "test", format="opv2v")[0]  # wrong on purpose
    # Read as world boxes keyed by raw id, the two vehicles' ids 0, 1, ... collide: fewer boxes.
    assert len(as_world.gt.boxes) < len(auto.gt.boxes)


# ----------------------------------------------------------------------------------- V2XSet, KITTI

def test_v2xset_roadside_unit_is_a_sender_never_the_receiver(format_roots):
    dataset = open_dataset(format_roots["v2xset"], "test")
    frame = dataset[0]
    assert frame.receiver.cav_id >= 0 and [a.cav_id for a in frame.senders] == [-1]
    assert -1 in frame.gt.visibility
    assert open_dataset(format_roots["v2xset"], "test", ego=-1)[0].receiver.cav_id == -1


def test_kitti_layout_is_detected(format_roots):
    dataset = open_dataset(format_roots["kitti"], "training")
    assert isinstance(dataset, KittiDataset) and len(dataset) == 2
    frame = dataset[0]
    original = simulated_frames()[0]
    labelled = original.gt_in_receiver_frame()[original.gt.visibility[original.receiver.cav_id] > 0]
    labelled = labelled[labelled[:, 0] > 1.0]
    np.testing.assert_allclose(_sort_rows(frame.gt.boxes), _sort_rows(labelled), atol=2e-5)
    assert frame.camera is not None and len(frame.camera.dontcare) == 1
    with pytest.raises(ValueError, match="--ego 3"):
        open_dataset(format_roots["kitti"], "training", ego=3)


def test_read_ahead_keeps_the_order_reads_one_ahead_and_raises_at_the_bad_item():
    import threading

    from coff.data.datasets import read_ahead

    read = []

    def frames():
        for k in range(4):
            read.append((k, threading.current_thread().name))
            if k == 3:
                raise ValueError("frame 3 is corrupt")
            yield k

    got = []
    with pytest.raises(ValueError, match="frame 3 is corrupt"):
        for item in read_ahead(frames()):
            got.append(item)
            assert len(read) <= item + 2  # never more than one frame ahead of the caller
    assert got == [0, 1, 2] and [k for k, _ in read] == [0, 1, 2, 3]
    assert all(name.startswith("read-ahead") for _, name in read)  # read beside the caller, not by it
