"""``coff eval --message`` and the link model: what the receiver fuses is what real messages carry."""
import numpy as np
import pytest

from coff.eval.experiments import run_experiments
from coff.eval.records import EvalConfig
from coff.eval.summaries import summarize
from coff.fusion.config import FusionConfig
from coff.v2v.message import encode_message

from test_eval_report_run import detector, synthetic_frame  # noqa: F401 (the tiny detector fixture)

FRAMES = [synthetic_frame("intersection_0_000", "000068", 1), synthetic_frame("parking_0_000", "000068", 2)]
QUICK = dict(sensitivity=False, senders_study=False, bootstrap=0)


def _run(detector, **cfg):
    eval_cfg = EvalConfig(**QUICK, **cfg)
    run = run_experiments(detector, FRAMES, FusionConfig(), eval_cfg, progress=False)
    return run, summarize(run, eval_cfg, FusionConfig(), {"data": "synthetic", "split": "test"})


def _same(a, b) -> bool:
    return len(a.scores) == len(b.scores) and np.allclose(a.boxes, b.boxes) and np.allclose(a.scores, b.scores)


@pytest.fixture(scope="module")
def plain(detector):
    return _run(detector)


def test_a_lossless_message_changes_nothing_and_its_bytes_are_a_real_messages(detector, plain):
    run, summary = _run(detector, message="sparse32,none")
    for before, after in zip(plain[0].records, run.records):
        for method in ("fcooper", "coff", "attfuse"):
            assert _same(before.detections[method], after.detections[method]), method
    frame = FRAMES[0]
    sender_map = detector.encode_batch([frame.agents[1].points])[0]
    expect = len(encode_message(sender_map, sender=1, seq=0, gen_ns=0, scenario="eval", frame="000000",
                                pose=np.zeros(6), grid=detector.cfg.grid, model=detector.model_id,
                                encoding="sparse32", compression="none")) + 72
    # the header carries the sender's encode time in microseconds, whose number of digits varies by run
    assert abs(run.records[0].payload_bytes["message"] - expect) <= 4
    assert summary["bandwidth"]["feature_encoding"] == "message"
    assert summary["config"]["eval"]["message"] == "sparse32,none"


def test_a_message_without_cells_leaves_the_receiver_alone(detector):
    run, _ = _run(detector, message="sparse16,select=1:0")  # no cell scores >= 1: an empty message
    for record in run.records:
        assert _same(record.detections["fcooper"], record.detections["ego"])
        assert record.payload_bytes["message"] < 1000


@pytest.mark.parametrize("link, key", [(dict(link_mbps=0.01), "late"), (dict(link_mbps=1e3, link_loss=1.0), "lost")])
def test_messages_late_or_lost_on_the_link_are_not_fused(detector, plain, link, key):
    run, summary = _run(detector, **link)
    for record in run.records:
        assert record.link["messages"] == 1 and record.link[key] == 1
        assert _same(record.detections["fcooper"], record.detections["ego"])
        assert _same(record.detections["late"], plain[0].records[run.records.index(record)].detections["late"])
    assert summary["bandwidth"]["link"]["frames_with_late_or_lost"] == len(FRAMES)


def test_a_fast_link_delivers_every_message(detector):
    fast, _ = _run(detector, link_mbps=1e3)
    slow, _ = _run(detector, message="sparse16,zstd")  # the message a link carries by default
    for a, b in zip(fast.records, slow.records):
        assert a.link == {"messages": 1, "late": 0, "lost": 0}
        assert _same(a.detections["fcooper"], b.detections["fcooper"])
