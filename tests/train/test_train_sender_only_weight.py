"""train.sender_only_weight: the cars only a sender sees weigh more in every loss term, and nothing else moves."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from coff.model.config import TrainConfig
from coff.model.detector import CooperativeDetector
from coff.train.dataset import sender_only_weights, training_boxes
from coff.train.synthetic import synthetic_frames, tiny_model_config


def _frame_with_sender_only_cars():
    frame = synthetic_frames(1, seed=3, points_per_box=150, ground_points=1000)[0]
    visibility = {cav: np.asarray(v).copy() for cav, v in frame.gt.visibility.items()}
    own = visibility[frame.receiver.cav_id]
    own[:2] = 0  # the receiver has no point on the first two cars ...
    for cav in visibility:
        if cav != frame.receiver.cav_id:
            visibility[cav][:2] = 40  # ... and a sender has 40 on each
    return dataclasses.replace(frame, gt=dataclasses.replace(frame.gt, visibility=visibility))


def test_weights_mark_the_cars_only_a_sender_sees():
    frame = _frame_with_sender_only_cars()
    grid = tiny_model_config().grid
    boxes = training_boxes(frame, grid, "fcooper", 1)
    weights = sender_only_weights(frame, grid, "fcooper", 1, 3.0)
    assert grid.contains(frame.gt_in_receiver_frame()[:2, :2]).all()  # both altered cars are counted
    assert len(weights) == len(boxes) >= 3
    assert weights[:2].tolist() == [3.0, 3.0] and np.all(weights[2:] == 1.0)  # the boxes keep the GT's order
    assert np.all(sender_only_weights(frame, grid, "ego", 1, 3.0) == 1.0)  # ego learns its own cars only
    assert len(sender_only_weights(frame, grid, "ego", 1, 3.0)) == len(training_boxes(frame, grid, "ego", 1))


def test_loss_with_unit_weights_is_the_plain_loss_and_weights_scale_the_positive_terms():
    torch.manual_seed(0)
    det = CooperativeDetector(tiny_model_config()).eval()
    frame = synthetic_frames(1, seed=1)[0]
    gt = torch.from_numpy(frame.gt_in_receiver_frame()).float()[:3]
    out = det.head(det.encode_batch([torch.from_numpy(frame.receiver.points)]))
    plain = det.loss(out, [gt])
    ones = det.loss(out, [gt], [torch.ones(3)])
    for key in plain:
        assert torch.allclose(plain[key], ones[key], rtol=1e-5), key
    doubled = det.loss(out, [gt], [torch.full((3,), 2.0)])
    assert torch.allclose(doubled["reg"], 2 * plain["reg"], rtol=1e-5)
    assert torch.allclose(doubled["dir"], 2 * plain["dir"], rtol=1e-5)
    assert plain["cls"] < doubled["cls"] < 2 * plain["cls"]  # the negatives keep weight 1
    one_box = det.loss(out, [gt], [torch.tensor([2.0, 1.0, 1.0])])
    assert plain["reg"] < one_box["reg"] < doubled["reg"]


def test_bad_weight_is_refused():
    with pytest.raises(ValueError, match="sender_only_weight"):
        TrainConfig(sender_only_weight=0.0)
