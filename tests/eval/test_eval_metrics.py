"""Hand-computed matching, precision / recall / AP cases for coff.eval.metrics."""
import math

import numpy as np
import pytest

from coff.eval import metrics
from coff.geometry.grid import BEVGrid
from coff.eval.metrics import (
    FrameEval, by_distance, evaluate, gt_filter, match_frame, match_split, per_frame_recall, pr_curve,
)


def car(x, y=0.0, z=0.0, yaw=0.0):
    """A 4 x 2 x 1.5 box; two such boxes offset by d along x have BEV IoU 2(4-d) / (16 - 2(4-d))."""
    return [x, y, z, 4.0, 2.0, 1.5, yaw]


def boxes(*rows):
    return np.array(rows, dtype=np.float64).reshape(-1, 7)


def frame(dets, scores, gts):
    return FrameEval(boxes(*dets), np.array(scores, dtype=np.float64), boxes(*gts))


def test_perfect_detector():
    frames = [frame([car(5), car(15, 3)], [0.9, 0.8], [car(5), car(15, 3)]),
              frame([car(30, -4)], [0.6], [car(30, -4)])]
    res = evaluate(frames)
    assert res["all"] == {"precision": 1.0, "recall": 1.0, "ap": 1.0, "tp": 3, "fp": 0, "gt": 3, "gt_matched": 3}
    assert res["near"]["tp"] == 2 and res["far"]["tp"] == 1 and res["far"]["ap"] == 1.0


def test_three_detections_two_gt_hand_ap():
    # sorted: 0.9 FP, 0.8 TP, 0.7 TP -> P = 0, 1/2, 2/3 at R = 0, 1/2, 1 -> AP = 1/2*2/3 + 1/2*2/3
    frames = [frame([car(50, 30), car(10), car(20, 5)], [0.9, 0.8, 0.7], [car(10), car(20, 5)])]
    res = evaluate(frames, score_threshold=0.5)["all"]
    assert res["ap"] == pytest.approx(2 / 3)
    assert (res["tp"], res["fp"], res["gt"]) == (2, 1, 2)
    assert res["precision"] == pytest.approx(2 / 3) and res["recall"] == 1.0
    at_075 = evaluate(frames, score_threshold=0.75)["all"]
    assert (at_075["tp"], at_075["fp"], at_075["precision"], at_075["recall"]) == (1, 1, 0.5, 0.5)
    precision, recall, thresholds = pr_curve(frames)
    np.testing.assert_allclose(precision, [0.0, 0.5, 2 / 3])
    np.testing.assert_allclose(recall, [0.0, 0.5, 1.0])
    np.testing.assert_allclose(thresholds, [0.9, 0.8, 0.7])


def test_ap_sorts_across_the_split_not_per_frame():
    # frame A: 0.9 TP, 0.3 FP; frame B: 0.6 FP, 0.5 TP; 2 GT in all.
    # global order 0.9 T, 0.6 F, 0.5 T, 0.3 F: (P, R) = (1, .5) (.5, .5) (2/3, 1) (.5, 1) -> AP = .5 + .5 * 2/3
    # per-frame order 0.9 T, 0.3 F, 0.6 F, 0.5 T would give (1, .5) ... (.5, 1) -> AP = .75
    frames = [frame([car(10), car(40, 20)], [0.9, 0.3], [car(10)]),
              frame([car(40, -20), car(12, 4)], [0.6, 0.5], [car(12, 4)])]
    ap = evaluate(frames)["all"]["ap"]
    assert ap == pytest.approx(5 / 6)
    assert ap != pytest.approx(0.75)


def test_score_ties_match_by_index_and_form_one_threshold():
    # equal scores: the lower original index is visited first and takes the GT
    m = match_frame(boxes(car(10.5), car(10.1)), np.array([0.8, 0.8]), boxes(car(10)))
    np.testing.assert_array_equal(m.is_tp, [True, False])
    np.testing.assert_array_equal(m.gt_pred, [0])
    # a TP and an FP with the same score: one curve point (P=1/2, R=1) whatever their order
    for order in ([0, 1], [1, 0]):
        dets = [car(10), car(60, 30)]
        f = frame([dets[i] for i in order], [0.8, 0.8], [car(10)])
        res = evaluate([f])["all"]
        assert res["ap"] == pytest.approx(0.5)
        precision, recall, thresholds = pr_curve([f])
        np.testing.assert_allclose([precision[0], recall[0], thresholds[0]], [0.5, 1.0, 0.8])
        assert len(thresholds) == 1


def test_no_detections():
    res = evaluate([frame([], [], [car(10), car(30)])])
    for key in ("all", "near", "far"):
        assert math.isnan(res[key]["precision"])
        assert res[key]["recall"] == 0.0 and res[key]["ap"] == 0.0 and res[key]["tp"] == 0
    assert res["all"]["gt"] == 2


def test_no_ground_truth():
    res = evaluate([frame([car(10), car(30)], [0.9, 0.7], [])])["all"]
    assert math.isnan(res["recall"]) and math.isnan(res["ap"])
    assert res["precision"] == 0.0 and res["fp"] == 2
    nothing = evaluate([frame([], [], [])])["all"]
    assert all(math.isnan(nothing[k]) for k in ("precision", "recall", "ap"))


def test_one_detection_overlapping_two_gt():
    gts = boxes(car(11.0), car(9.5))  # IoU with a det at 10: GT0 0.6, GT1 7/9
    single = match_frame(boxes(car(10)), np.array([0.9]), gts)
    np.testing.assert_array_equal(single.pred_gt, [1])  # the higher IoU wins
    np.testing.assert_array_equal(single.gt_matched, [False, True])
    assert single.pred_iou[0] == pytest.approx(7 / 9)
    assert evaluate([FrameEval(boxes(car(10)), [0.9], gts)])["all"]["recall"] == 0.5
    # a second detection whose best GT (GT1, IoU .702) is taken falls back to GT0 (IoU .667)
    both = match_frame(boxes(car(10), car(10.2)), np.array([0.9, 0.8]), gts)
    np.testing.assert_array_equal(both.is_tp, [True, True])
    np.testing.assert_array_equal(both.pred_gt, [1, 0])
    # but below the IoU threshold it is a false positive
    low = match_frame(boxes(car(10), car(9.6)), np.array([0.9, 0.8]), gts)  # GT0 IoU 0.48
    np.testing.assert_array_equal(low.is_tp, [True, False])
    np.testing.assert_array_equal(low.pred_gt, [1, -1])


def test_near_far_counts():
    frames = [frame([car(10), car(25), car(50)], [0.9, 0.8, 0.7], [car(10), car(25), car(30)])]
    res = evaluate(frames)
    assert (res["near"]["tp"], res["near"]["fp"], res["near"]["gt"]) == (1, 0, 1)
    assert (res["far"]["tp"], res["far"]["fp"], res["far"]["gt"]) == (1, 1, 2)
    assert res["far"]["precision"] == 0.5 and res["far"]["recall"] == 0.5
    assert (res["all"]["tp"], res["all"]["fp"], res["all"]["gt"]) == (2, 1, 3)
    custom = evaluate(frames, bins=((0, 27), (27, 100)))
    assert set(custom) == {"all", "0-27", "27-100"}
    assert (custom["0-27"]["tp"], custom["27-100"]["fp"], custom["27-100"]["gt"]) == (2, 1, 1)


def test_match_straddling_the_bin_edge():
    # GT at 19.8 m (near) matched by a detection at 20.2 m (far), IoU 0.82
    res = evaluate([frame([car(20.2)], [0.9], [car(19.8)])])
    assert (res["near"]["gt"], res["near"]["gt_matched"], res["near"]["tp"]) == (1, 1, 0)
    assert res["near"]["recall"] == 1.0 and math.isnan(res["near"]["precision"])
    assert (res["far"]["tp"], res["far"]["gt"], res["far"]["precision"]) == (1, 0, 1.0)
    assert math.isnan(res["far"]["recall"])


def test_iou_threshold_and_3d_iou():
    f = frame([car(10.0, z=0.0)], [0.9], [car(11.0, z=0.0)])  # BEV IoU 0.6
    assert evaluate([f], iou_threshold=0.5)["all"]["tp"] == 1
    assert evaluate([f], iou_threshold=0.7)["all"]["tp"] == 0
    lifted = frame([car(10.0, z=0.75)], [0.9], [car(10.0, z=0.0)])  # same footprint, half the height: 3D IoU 1/3
    assert evaluate([lifted], iou="bev")["all"]["tp"] == 1
    assert evaluate([lifted], iou="3d")["all"]["tp"] == 0
    with pytest.raises(ValueError):
        evaluate([lifted], iou="2d")


def test_matches_reused_only_with_same_settings():
    frames = [frame([car(10), car(25)], [0.9, 0.4], [car(10), car(25)])]
    matches = match_split(frames, iou_threshold=0.5)
    assert evaluate(matches, score_threshold=0.3) == evaluate(frames, score_threshold=0.3)
    assert evaluate(matches, score_threshold=0.5)["all"]["recall"] == 0.5
    with pytest.raises(ValueError):
        evaluate(matches, iou_threshold=0.7)


def test_per_frame_recall():
    frames = [frame([car(10)], [0.9], [car(10), car(30)]),
              frame([], [], []),
              frame([car(5), car(30)], [0.9, 0.2], [car(5), car(30)])]
    np.testing.assert_allclose(per_frame_recall(frames), [0.5, np.nan, 0.5])
    np.testing.assert_allclose(per_frame_recall(frames, score_threshold=0.1), [0.5, np.nan, 1.0])
    np.testing.assert_allclose(per_frame_recall(frames, distance_range=(20, math.inf)), [0.0, np.nan, 0.0])


def test_by_distance_bins_add_up():
    frames = [frame([car(5), car(15), car(33), car(45, 10)], [0.9, 0.8, 0.7, 0.6],
                    [car(5), car(15.5), car(34), car(70)])]
    curve = by_distance(frames, edges=(0, 10, 20, 40, 80))
    np.testing.assert_array_equal(curve["gt"], [1, 1, 1, 1])
    np.testing.assert_array_equal(curve["tp"], [1, 1, 1, 0])
    np.testing.assert_array_equal(curve["fp"], [0, 0, 0, 1])
    np.testing.assert_allclose(curve["recall"], [1, 1, 1, 0])
    np.testing.assert_allclose(curve["centres"], [5, 15, 30, 60])
    total = evaluate(frames)["all"]
    assert curve["tp"].sum() == total["tp"] and curve["gt"].sum() == total["gt"]
    with pytest.raises(ValueError):
        by_distance(frames, edges=(10, 5))


def test_gt_filter():
    grid = BEVGrid(x_range=(-40.0, 40.0), y_range=(-40.0, 40.0), cell=0.4, stride=2)
    gt = boxes(car(10), car(39.9, -39.9), car(45), car(-20, 5), car(0, 40.0))
    points = np.array([5, 1, 30, 0, 9])
    np.testing.assert_array_equal(gt_filter(gt, points, grid), [True, True, False, False, False])
    np.testing.assert_array_equal(gt_filter(gt, points, grid, min_points=2), [True, False, False, False, False])
    np.testing.assert_array_equal(gt_filter(gt, points, grid, min_points=0), [True, True, False, True, False])
    with pytest.raises(ValueError):
        gt_filter(gt, points[:3], grid)


def test_box_agreement_known_answer():
    from coff.data.types import Detections
    from coff.eval.metrics import box_agreement

    car = lambda x, yaw=0.0: [x, 0.0, -1.0, 4.0, 1.8, 1.5, yaw]
    ref = Detections(np.array([car(10), car(20), car(30)]), np.array([0.9, 0.8, 0.3]))
    # the first is found shifted 0.2 m and turned by 180 + 10 degrees, the second is missed,
    # the third is below the reference score threshold and not compared
    cand = Detections(np.array([car(10.2, np.pi + np.radians(10)), car(45)]), np.array([0.7, 0.6]))
    a = box_agreement(ref, cand, min_score=0.5)
    assert a.ref == 2 and a.matched == 1
    np.testing.assert_allclose([a.centre_m[0], a.yaw_deg[0], a.score[0]], [0.2, 10.0, 0.2], atol=1e-9)
    assert box_agreement(ref, cand, region=np.array([False, True, True])).matched == 0


# ----------------------------------------------------------------------------- ignored detections

def ignored(dets, scores, gts, ignore):
    return FrameEval(boxes(*dets), np.array(scores, dtype=np.float64), boxes(*gts), np.array(ignore, dtype=bool))


def test_ignored_false_positive_is_dropped():
    # sorted 0.9 FP, 0.8 TP, 0.7 TP (AP 2/3, precision 2/3, see above); ignoring the FP leaves a perfect split
    dets, scores, gts = [car(50, 30), car(10), car(20, 5)], [0.9, 0.8, 0.7], [car(10), car(20, 5)]
    plain = evaluate([frame(dets, scores, gts)])["all"]
    res = evaluate([ignored(dets, scores, gts, [True, False, False])])["all"]
    assert (plain["ap"], plain["fp"]) == (pytest.approx(2 / 3), 1)
    assert res == {"precision": 1.0, "recall": 1.0, "ap": 1.0, "tp": 2, "fp": 0, "gt": 2, "gt_matched": 2}
    precision, recall, thresholds = pr_curve([ignored(dets, scores, gts, [True, False, False])])
    np.testing.assert_allclose(thresholds, [0.8, 0.7])
    np.testing.assert_allclose(precision, [1.0, 1.0])
    np.testing.assert_allclose(recall, [0.5, 1.0])


def test_ignored_false_positive_in_the_middle():
    # 0.9 TP, 0.8 FP, 0.7 TP: (P, R) = (1, .5) (.5, .5) (2/3, 1) -> AP 1/2 + 1/2 * 2/3 = 5/6; ignored FP -> AP 1
    dets, scores, gts = [car(10), car(50, 30), car(20, 5)], [0.9, 0.8, 0.7], [car(10), car(20, 5)]
    assert evaluate([frame(dets, scores, gts)])["all"]["ap"] == pytest.approx(5 / 6)
    res = evaluate([ignored(dets, scores, gts, [False, True, False])], score_threshold=0.75)["all"]
    assert res["ap"] == 1.0 and (res["tp"], res["fp"], res["precision"], res["recall"]) == (1, 0, 1.0, 0.5)
    # the distance bins drop it too (it lies in the far bin)
    curve = by_distance([ignored(dets, scores, gts, [False, True, False])], edges=(0, 30, 80))
    np.testing.assert_array_equal(curve["fp"], [0, 0])
    np.testing.assert_array_equal(curve["tp"], [2, 0])
    curve_plain = by_distance([frame(dets, scores, gts)], edges=(0, 30, 80))
    np.testing.assert_array_equal(curve_plain["fp"], [0, 1])


def test_ignored_detection_that_matches_stays_tp():
    dets, scores, gts = [car(50, 30), car(10), car(20, 5)], [0.9, 0.8, 0.7], [car(10), car(20, 5)]
    only_tp_ignored = evaluate([ignored(dets, scores, gts, [False, True, True])])
    assert only_tp_ignored == evaluate([frame(dets, scores, gts)])  # matched: counted as before
    all_ignored = evaluate([ignored(dets, scores, gts, [True, True, True])])["all"]
    assert (all_ignored["tp"], all_ignored["fp"], all_ignored["gt_matched"], all_ignored["ap"]) == (2, 0, 2, 1.0)
    # matching itself is unchanged: an ignored detection still takes its GT first (higher score), and the
    # lower-scored duplicate becomes an FP that counts
    dup = ignored([car(10), car(10.2)], [0.9, 0.8], [car(10)], [True, False])
    res = evaluate([dup])["all"]
    assert (res["tp"], res["fp"]) == (1, 1)


def test_ignore_none_equals_old_results_and_validation():
    rng = np.random.default_rng(0)
    frames, frames_false = [], []
    for _ in range(8):
        gts = [car(x, y) for x, y in zip(rng.uniform(2, 50, 4), rng.uniform(-15, 15, 4))]
        dets = [[g[0] + rng.normal(0, 0.7), g[1], 0.0, 4.0, 2.0, 1.5, 0.0] for g in gts[:3]] + [car(60, -30)]
        scores = rng.uniform(0.1, 1.0, len(dets)).round(1)  # some ties
        frames.append(frame(dets, scores, gts))
        frames_false.append(ignored(dets, scores, gts, [False] * len(dets)))
    bins = ((0, 10), (10, 30), (30, 100))
    assert evaluate(frames, bins=bins) == evaluate(frames_false, bins=bins)
    for x, y in zip(pr_curve(frames), pr_curve(frames_false)):
        np.testing.assert_array_equal(x, y)
    for key, value in by_distance(frames).items():
        np.testing.assert_array_equal(value, by_distance(frames_false)[key])
    np.testing.assert_array_equal(per_frame_recall(frames), per_frame_recall(frames_false))
    assert FrameEval(boxes(), [], boxes(), []).pred_ignore.shape == (0,)
    with pytest.raises(ValueError, match="ignore flags"):
        FrameEval(boxes(car(10)), [0.9], boxes(), np.array([True, False]))
    with pytest.raises(ValueError, match="bool"):
        FrameEval(boxes(car(10)), [0.9], boxes(), np.array([1]))


def test_ignored_detections_dropped_in_bootstrap_stats():
    from coff.eval import stats
    from coff.data.types import Detections

    dets, scores, gts = [car(10), car(50, 30), car(20, 5)], [0.9, 0.8, 0.7], [car(10), car(20, 5)]
    frames = [ignored(dets, scores, gts, [False, True, False]), frame([car(30)], [0.6], [car(30)])]
    sm = stats.sort_matches(match_split(frames))
    assert len(sm.det_score) == 3 and sm.det_tp.all()
    ci = stats.bootstrap_ci(frames, n_resamples=50)
    assert ci["ap"] == evaluate(frames)["all"]["ap"] == 1.0
    plain = stats.bootstrap_ci([frame(dets, scores, gts), frames[1]], n_resamples=0)
    assert plain["ap"] < 1.0
    built = FrameEval.from_detections(Detections(boxes(*dets), scores), boxes(*gts), np.array([False, True, False]))
    assert evaluate([built]) == evaluate([frames[0]])


def test_match_frame_repeats_come_from_the_cache_and_keep_threshold_and_content_apart(monkeypatch):
    calls = []
    real = metrics._match
    monkeypatch.setattr(metrics, "_match", lambda *a: calls.append(a[1]) or real(*a))
    monkeypatch.setattr(metrics, "_MATCH_CACHE", metrics.OrderedDict())
    gt = np.array([[10.0, 0, 0, 4, 2, 1.5, 0]])
    pred = np.array([[10.6, 0, 0, 4, 2, 1.5, 0]])  # BEV IoU 3.4 / 4.6 = 0.739
    assert metrics.match_frame(pred, [0.9], gt, 0.5).is_tp.tolist() == [True]
    assert metrics.match_frame(pred.copy(), np.array([0.9]), gt.copy(), 0.5).is_tp.tolist() == [True]
    assert calls == [0.5]  # the same content in other arrays: no second matching
    assert metrics.match_frame(pred, [0.9], gt, 0.75).is_tp.tolist() == [False]  # a threshold of its own
    moved = pred + [[1.0, 0, 0, 0, 0, 0, 0]]  # IoU 2.4 / 5.6 = 0.43
    assert metrics.match_frame(moved, [0.9], gt, 0.5).is_tp.tolist() == [False]
    assert calls == [0.5, 0.75, 0.5]
