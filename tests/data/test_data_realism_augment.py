"""Realism augmentations: point drop, intensity jitter, GT sampling, and their wiring into training."""
import dataclasses

import numpy as np
import pytest

from coff.data.augment import augment_frame, drop_points, jitter_intensity
from coff.data.gt_sampling import ObjectBank, paste_objects
from coff.data.types import GroundTruth
from coff.geometry.boxes import points_in_boxes
from coff.geometry.conventions import wrap_angle
from coff.geometry.iou import bev_iou
from coff.model.config import TrainConfig
from coff.train.dataset import Realism, TrainFrames
from coff.train.synthetic import agent_pose, car_box, synthetic_frame, synthetic_frames


def _frame(seed=0, boxes=None):
    rng = np.random.default_rng(seed)
    boxes = np.stack([car_box(10, 3, 0.3), car_box(18, -4, -1.0)]) if boxes is None else boxes
    frame = synthetic_frame(boxes, [agent_pose(5, 2, 0.4), agent_pose(25, 0, 2.0)], rng)
    for agent in frame.agents:  # varied intensities, so a mean can move both ways
        agent.points[:, 3] = rng.uniform(0.05, 0.95, size=len(agent.points))
    frame.gt.kinds = ["car"] * len(frame.gt.ids)
    return frame


def _same_poses_and_gt(a, b):
    for x, y in zip(a.agents, b.agents):
        assert np.array_equal(x.pose, y.pose) and x.cav_id == y.cav_id
    assert np.array_equal(a.gt.boxes, b.gt.boxes) and np.array_equal(a.gt.ids, b.gt.ids)
    assert a.gt.visibility.keys() == b.gt.visibility.keys()
    assert all(np.array_equal(a.gt.visibility[k], b.gt.visibility[k]) for k in a.gt.visibility)


def _sorted_rows(points):
    return points[np.lexsort(points.T[::-1])]


# ------------------------------------------------------------------------------ point drop


def test_drop_points_share_within_bounds_and_poses_gt_unchanged():
    frame = _frame()
    shares = []
    for seed in range(20):
        out = drop_points(frame, np.random.default_rng(seed), max_share=0.4)
        _same_poses_and_gt(frame, out)
        for before, after in zip(frame.agents, out.agents):
            share = 1 - len(after.points) / len(before.points)
            assert 0 <= share <= 0.4 + 1e-3
            shares.append(share)
            kept = {tuple(p) for p in before.points}  # a subset of the original points, never new ones
            assert all(tuple(p) in kept for p in after.points[:50])
    assert max(shares) > 0.2  # the share is drawn, not always 0
    assert len(drop_points(frame, np.random.default_rng(0), 0.0).receiver.points) == len(frame.receiver.points)


# ------------------------------------------------------------------------ intensity jitter


def test_intensity_jitter_stays_in_unit_range_and_moves_mean_only_with_sigma():
    frame = _frame()
    same = jitter_intensity(frame, np.random.default_rng(0), 0.0)
    for before, after in zip(frame.agents, same.agents):
        assert np.array_equal(before.points, after.points)
    means = []
    for seed in range(5):
        out = jitter_intensity(frame, np.random.default_rng(seed), 0.5)
        _same_poses_and_gt(frame, out)
        for before, after in zip(frame.agents, out.agents):
            assert np.array_equal(before.points[:, :3], after.points[:, :3])
            assert after.points[:, 3].min() >= 0 and after.points[:, 3].max() <= 1
            means.append(abs(after.points[:, 3].mean() - before.points[:, 3].mean()))
    assert min(means) > 1e-4 and max(means) > 0.02


# ---------------------------------------------------------------------------- GT sampling


def test_bank_round_trip_gives_back_points_and_world_box():
    frame = _frame()
    bank = ObjectBank.from_frames([frame], min_points=20)
    assert len(bank) == 2
    obj = bank.objects[0]
    original = frame.gt_in_receiver_frame()[0]
    cut = original.copy()
    cut[3:5] += 0.2
    expected = frame.receiver.points[points_in_boxes(frame.receiver.points, cut[None])[0]]
    assert len(obj.points) == len(expected) >= 20
    assert np.all(np.abs(obj.points[:, :2]) <= cut[3:5] / 2 + 1e-5)  # stored in the box's own frame

    no_boxes = np.zeros(0, dtype=np.int64)
    empty_gt = GroundTruth(np.zeros((0, 7)), no_boxes, {0: no_boxes, 1: no_boxes}, [])
    receiver = dataclasses.replace(frame.receiver, points=np.zeros((0, 4), np.float32))
    empty = dataclasses.replace(frame, agents=[receiver] + frame.senders, gt=empty_gt)
    out = paste_objects(empty, np.random.default_rng(0), ObjectBank([obj]), count=1)
    assert np.allclose(_sorted_rows(out.receiver.points), _sorted_rows(expected), atol=1e-5)
    assert np.allclose(out.gt.boxes[0, :6], frame.gt.boxes[0, :6], atol=1e-9)
    assert abs(wrap_angle(out.gt.boxes[0, 6] - frame.gt.boxes[0, 6])) < 1e-9
    assert out.gt.visibility[0][0] > 0 and out.gt.visibility[1][0] == 0
    assert out.gt.kinds == ["car"]
    assert out.senders[0] is frame.senders[0]  # the senders do not see pasted cars


def _bank_from_other_scenes():
    return ObjectBank.from_frames(synthetic_frames(12, seed=5, n_cars=6, x_range=(-25, 25), y_range=(-25, 25)))


def test_paste_never_overlaps_keeps_ids_unique_and_visibility_aligned():
    bank = _bank_from_other_scenes()
    assert len(bank) > 40
    frame = _frame()
    pasted_any = 0
    for seed in range(10):
        out = paste_objects(frame, np.random.default_rng(seed), bank, count=15)
        n_old, n = len(frame.gt.ids), len(out.gt.ids)
        pasted_any += n - n_old
        assert n <= n_old + 15
        assert len(np.unique(out.gt.ids)) == n and out.gt.ids[n_old:].min() > frame.gt.ids.max()
        assert all(len(v) == n for v in out.gt.visibility.values()) and len(out.gt.kinds) == n
        assert np.array_equal(out.gt.boxes[:n_old], frame.gt.boxes)  # existing boxes untouched
        iou = bev_iou(out.gt.boxes, out.gt.boxes)
        np.fill_diagonal(iou, 0)
        assert iou.max() == 0  # not onto an existing box, nor onto one pasted before
        assert np.all(out.gt.visibility[1][n_old:] == 0) and np.all(out.gt.visibility[0][n_old:] > 0)
        assert np.array_equal(out.senders[0].points, frame.senders[0].points)
    assert pasted_any > 10


def test_paste_is_deterministic_and_skips_boxes_on_existing_ones():
    bank = _bank_from_other_scenes()
    frame = _frame()
    a = paste_objects(frame, np.random.default_rng(3), bank, 10)
    b = paste_objects(frame, np.random.default_rng(3), bank, 10)
    assert np.array_equal(a.receiver.points, b.receiver.points) and np.array_equal(a.gt.boxes, b.gt.boxes)
    # a bank made of this frame's own cars can only land on them: nothing is pasted
    own = paste_objects(frame, np.random.default_rng(0), ObjectBank.from_frames([frame]), 5)
    assert len(own.gt.ids) == len(frame.gt.ids)


# ------------------------------------------------------------------------ training wiring


def test_train_frames_defaults_equal_plain_augmentation():
    frames = synthetic_frames(3, seed=2)
    data = TrainFrames(frames, seed=4, augment=True)
    for index, epoch in ((0, 0), (2, 3)):
        got = data[(index, epoch)]
        want = augment_frame(frames[index], np.random.default_rng([4, epoch, index]))
        for x, y in zip(got.agents, want.agents):
            assert np.array_equal(x.points, y.points) and np.array_equal(x.pose, y.pose)
        assert np.array_equal(got.gt.boxes, want.gt.boxes) and np.array_equal(got.gt.ids, want.gt.ids)


def test_train_frames_realism_adds_boxes_and_is_deterministic():
    frames = synthetic_frames(6, seed=3, n_cars=5, x_range=(-20, 20), y_range=(-20, 20))
    realism = Realism(point_drop=0.3, intensity_jitter=0.2, gt_sampling=8, gt_bank_frames=4)
    data = TrainFrames(frames, seed=1, augment=True, realism=realism)
    assert len(data.object_bank()) > 0
    added = 0
    for index in range(len(frames)):
        a, b = data[(index, 2)], TrainFrames(frames, seed=1, augment=True, realism=realism)[(index, 2)]
        assert np.array_equal(a.receiver.points, b.receiver.points) and np.array_equal(a.gt.boxes, b.gt.boxes)
        added += len(a.gt.ids) - len(frames[index].gt.ids)
        assert all(len(v) == len(a.gt.ids) for v in a.gt.visibility.values())
    assert added > 0
    plain = TrainFrames(frames, seed=1, augment=False, realism=realism)[(0, 2)]
    assert plain is frames[0]  # augment off: no realism either


@pytest.mark.parametrize("field, value", [("point_drop", -0.1), ("point_drop", 0.95), ("intensity_jitter", -1.0),
                                          ("gt_sampling", -1), ("gt_bank_frames", 0)])
def test_config_rejects_bad_realism_values(field, value):
    with pytest.raises(ValueError, match=f"TrainConfig.{field}"):
        TrainConfig(**{field: value})
    cfg = TrainConfig(point_drop=0.5, intensity_jitter=0.1, gt_sampling=10, gt_bank_frames=50)
    assert Realism.of(cfg) == Realism(0.5, 0.1, 10, 50)
