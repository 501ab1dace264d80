"""Training data: GT filtering, deterministic augmentation, epoch order and sharding."""
import numpy as np

from coff.geometry.grid import BEVGrid
from coff.train.dataset import TrainFrames, epoch_batches, training_boxes
from coff.train.synthetic import agent_pose, car_box, synthetic_frame, synthetic_frames


def test_training_boxes_filter_by_grid_and_points():
    rng = np.random.default_rng(0)
    boxes = np.stack([car_box(10, 0, 0.0), car_box(10, 5, 0.5), car_box(-10, 0, 0.0)])  # last: behind receiver
    frame = synthetic_frame(boxes, [agent_pose(0, 0, 0), agent_pose(20, 0, np.pi)], rng)
    frame.gt.visibility[0] = np.array([50, 0, 50])  # receiver did not see box 1
    frame.gt.visibility[1] = np.array([10, 30, 0])
    grid = BEVGrid(x_range=(0.0, 70.4))  # the paper's front crop
    ego = training_boxes(frame, grid, "ego")
    coop = training_boxes(frame, grid, "fcooper")
    assert np.allclose(ego, boxes[:1], atol=1e-5)  # box 2 is outside the grid (x < 0)
    assert np.allclose(coop, boxes[:2], atol=1e-5)
    assert len(training_boxes(frame, grid, "fcooper", min_points=40)) == 1  # only box 0 (50 points)
    assert coop.dtype == np.float32


def test_epoch_batches_are_seeded_permutations_sharded_by_rank():
    a = epoch_batches(10, 2, seed=0, epoch=0)
    assert a == epoch_batches(10, 2, seed=0, epoch=0)
    assert a != epoch_batches(10, 2, seed=0, epoch=1)
    assert sorted(i for b in a for i, _ in b) == list(range(10)) and all(e == 0 for b in a for _, e in b)
    r0, r1 = epoch_batches(10, 2, 0, 3, rank=0, world_size=2), epoch_batches(10, 2, 0, 3, rank=1, world_size=2)
    assert len(r0) == len(r1) == 2  # 10 frames -> 2 steps of 2 x 2, the last 2 frames wait for the next epoch
    seen0, seen1 = {i for b in r0 for i, _ in b}, {i for b in r1 for i, _ in b}
    assert seen0.isdisjoint(seen1) and len(seen0 | seen1) == 8
    tiny = epoch_batches(1, 2, 0, 0, rank=1, world_size=2)  # fewer frames than one step: repeated
    assert len(tiny) == 1 and len(tiny[0]) == 2


def test_augmentation_depends_only_on_seed_epoch_index():
    frames = synthetic_frames(2, seed=1)
    data = TrainFrames(frames, seed=4, augment=True)
    a, b = data[(1, 0)], data[(1, 0)]
    assert np.array_equal(a.receiver.points, b.receiver.points)
    c = data[(1, 1)]
    assert not np.array_equal(a.receiver.points, c.receiver.points)
    plain = TrainFrames(frames, augment=False)[(1, 5)]
    assert plain is frames[1]


def _turns(max_deg: float | None, n: int = 60) -> np.ndarray:
    """|angle| (deg) the receiver's frame turned by under the dataset's flip / rotate / scale."""
    from coff.geometry.transforms import yaw_of
    from coff.train.dataset import Realism

    frames = synthetic_frames(1, seed=2)
    data = TrainFrames(frames, seed=0, augment=True)
    if max_deg is not None:
        data.realism = Realism(rotation_deg=max_deg)
    out = []
    for epoch in range(n):
        pose = data[(0, epoch)].receiver.pose
        flipped = np.linalg.det(pose[:2, :2] @ np.linalg.inv(frames[0].receiver.pose[:2, :2])) < 0
        if not flipped:  # a flip mirrors the world: its yaw is not the turn alone
            out.append(abs(np.degrees(yaw_of(np.linalg.inv(frames[0].receiver.pose) @ pose))))
    return np.array(out)


def test_rotation_covers_the_whole_ring_by_default_and_is_configurable():
    whole = _turns(None)
    assert whole.max() > 120  # the 360-degree grid: a car may turn to any side
    assert _turns(45.0).max() <= 45.0 + 1e-6
