"""The detector can learn: a few hundred steps on ONE frame find every GT box with a high score."""
import numpy as np
import torch

from coff.geometry.conventions import wrap_angle
from coff.geometry.iou import bev_iou
from coff.model.detector import CooperativeDetector
from coff.train.synthetic import synthetic_frames, tiny_model_config


def test_overfit_one_frame():
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # oversubscribed shared CPU: avoid OpenMP spin waits
    try:
        torch.manual_seed(0)
        det = CooperativeDetector(tiny_model_config())
        frame = synthetic_frames(1, seed=3)[0]
        points = torch.from_numpy(frame.receiver.points)
        gt = torch.from_numpy(frame.gt_in_receiver_frame()).float()
        optimizer = torch.optim.Adam(det.parameters(), lr=3e-3)
        first = None
        for _ in range(150):
            losses = det.loss(det([points]), [gt])
            first = float(losses["total"].detach()) if first is None else first
            optimizer.zero_grad()
            losses["total"].backward()
            optimizer.step()
        assert float(losses["total"].detach()) < 0.05 * first
        det.eval()
        with torch.no_grad():
            dets = det.decode(det([points]), score_threshold=0.3)[0]
    finally:
        torch.set_num_threads(before)
    iou = bev_iou(dets.boxes, gt.double().numpy())  # (N, M)
    best = iou.argmax(axis=0)
    assert len(dets) == len(gt)  # no duplicates, no false positives
    assert np.all(iou.max(axis=0) > 0.7)
    assert np.all(dets.scores[best] > 0.8)
    # the direction classifier got every heading right, not just modulo pi
    assert np.all(np.abs(wrap_angle(dets.boxes[best, 6] - gt[:, 6].numpy())) < 0.2)
