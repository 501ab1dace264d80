"""FrameInbox without a network: which senders a frame waits for, which it reports missing, the late rule."""
import queue
import time
from collections import Counter
from types import SimpleNamespace

import numpy as np

from coff.geometry.grid import BEVGrid
from coff.v2v.checks import CheckConfig
from coff.v2v.link import LinkModel, ShapedInbox
from coff.v2v.message import encode_message, parse_envelope
from coff.v2v.nodes import FrameInbox
from coff.v2v.transport import Liveliness, Received, data_key

SCENARIO = "town"
OWN = data_key(SCENARIO, 10)
POSE = np.eye(4)


class FakeTransport(Liveliness):
    """What FrameInbox reads from a Transport: the inbox queue and the liveliness sets."""

    def __init__(self, link: LinkModel | None = None):
        super().__init__()
        self.inbox = queue.Queue() if link is None else ShapedInbox(link)

    def deliver(self, cav: int, frame: str, seq: int, cells: int = 4, sent_ns: int | None = None) -> int:
        """Put a message of about ``cells`` x 16 bytes on the wire; returns its size."""
        fmap = np.ones((4, 1, cells), np.float32)
        data = encode_message(fmap, sender=cav, seq=seq, gen_ns=seq, scenario=SCENARIO, frame=frame,
                              pose=[0, 0, 0, 0, 0, 0], grid=BEVGrid(), model="m", encoding="dense32",
                              compression="none")
        self.inbox.put(Received(data_key(SCENARIO, cav), data, time.time_ns() if sent_ns is None else sent_ns))
        return len(data)


class FakeChecker:
    """Accepts every well-formed message (the checks themselves are tested in test_v2v_checks.py)."""

    def __init__(self):
        self.cfg, self.rejections, self.checked = CheckConfig(), Counter(), []

    def accept(self, data: bytes, now_ns: int, receiver_pose):
        self.checked.append(now_ns)
        return SimpleNamespace(header=parse_envelope(data).header, size=len(data))


def _inbox(transport, known=()):
    return FrameInbox(transport, FakeChecker(), OWN, known)


def _frame(inbox, transport, frame: str, senders: list[int], seq: int) -> list[str]:
    for cav in senders:
        transport.deliver(cav, frame, seq)
    started = time.monotonic()
    got = inbox.collect(frame, time.time_ns() + 30 * 10**9, True, POSE)  # a long budget: must not be waited out
    assert time.monotonic() - started < 5.0, "collect waited for a sender that is not alive"
    assert sorted(int(i.key.rsplit("/", 1)[-1]) for i in got.on_time) == sorted(senders)
    return inbox.missing(got.on_time)


def test_dead_sender_stays_missing_on_every_later_frame():
    transport = FakeTransport()
    inbox = _inbox(transport)  # no dataset cav list: known only from liveliness
    for cav in (11, 12):
        transport.mark(data_key(SCENARIO, cav), alive=True)
    assert _frame(inbox, transport, "000000", [11, 12], 0) == []
    transport.mark(data_key(SCENARIO, 12), alive=False)  # liveliness token gone: the sender died
    for seq, frame in enumerate(("000001", "000002", "000003"), start=1):
        assert _frame(inbox, transport, frame, [11], seq) == [data_key(SCENARIO, 12)]
    transport.mark(data_key(SCENARIO, 12), alive=True)  # back again and delivering
    assert _frame(inbox, transport, "000004", [11, 12], 4) == []


def test_missing_counts_dataset_cavs_and_senders_heard_once():
    transport = FakeTransport()
    known = [data_key(SCENARIO, c) for c in (10, 11, 12, 13)]  # the dataset's cavs, own (10) included
    inbox = _inbox(transport, known)
    transport.mark(data_key(SCENARIO, 11), alive=True)
    # 13 never started; 14 is not in the dataset and holds no token, but it is heard on frame 0
    assert _frame(inbox, transport, "000000", [11, 12, 14], 0) == [data_key(SCENARIO, 13)]
    assert _frame(inbox, transport, "000001", [11], 1) == [data_key(SCENARIO, c) for c in (12, 13, 14)]
    assert OWN not in inbox.senders()


def test_missing_is_in_sender_id_order():
    transport = FakeTransport()
    inbox = _inbox(transport, [data_key(SCENARIO, c) for c in (9, 100, 11)])
    assert inbox.missing([]) == [data_key(SCENARIO, c) for c in (9, 11, 100)]


# ------------------------------------------------------------------------------ the late rule

def _collect(inbox, frame: str, budget_s: float, now_ns=time.time_ns):
    started = time.monotonic()
    got = inbox.collect(frame, time.time_ns() + int(budget_s * 1e9), True, POSE, now_ns)
    return got, time.monotonic() - started


def _alive(transport, *cavs: int) -> None:
    for cav in cavs:
        transport.mark(data_key(SCENARIO, cav), alive=True)


def test_on_time_messages_are_checked_at_the_frame_clock_and_the_wait_ends_when_all_are_in():
    transport = FakeTransport(LinkModel(rate_mbps=27.0))
    inbox = _inbox(transport)
    _alive(transport, 11, 12)
    sizes = [transport.deliver(cav, "000000", 0, cells=600) for cav in (11, 12)]  # ~10 kB: 3 ms each on the link
    got, elapsed = _collect(inbox, "000000", 30.0, now_ns=lambda: 123)
    assert elapsed < 5.0 and [i.key for i in got.on_time] == [data_key(SCENARIO, c) for c in (11, 12)]
    assert got.late == [] and got.lost == [] and got.link_bytes == sum(sizes)
    assert inbox.checker.checked == [123, 123]  # checked with the frame's clock, once each


def test_never_waits_for_a_message_the_link_delivers_after_the_deadline():
    transport = FakeTransport(LinkModel(rate_mbps=0.1))  # 25 kB take 2 s on the link
    inbox = _inbox(transport)
    _alive(transport, 11)
    size = transport.deliver(11, "000000", 0, cells=1500)
    got, elapsed = _collect(inbox, "000000", 1.0)
    assert elapsed < 0.5, "collect waited for a message that arrives after the deadline"
    assert got.on_time == [] and got.late == ["11"] and got.link_bytes == size
    assert inbox.missing(got.on_time) == [data_key(SCENARIO, 11)]


def test_a_busy_channel_means_a_silent_sender_cannot_make_it_an_idle_one_is_waited_for():
    transport = FakeTransport(LinkModel(rate_mbps=0.1))
    inbox = _inbox(transport)
    _alive(transport, 11, 12)
    transport.deliver(11, "000000", 0, cells=1500)  # holds the channel for 2 s
    got, elapsed = _collect(inbox, "000000", 1.0)
    assert elapsed < 0.5 and got.late == ["11"]  # 12 has not sent, and nothing sent now arrives in time
    assert inbox.missing(got.on_time) == [data_key(SCENARIO, c) for c in (11, 12)]
    idle = FakeTransport(LinkModel(rate_mbps=27.0))
    _alive(idle, 12)
    got, elapsed = _collect(_inbox(idle), "000001", 0.3)  # the channel is free: 12 could still make it
    assert 0.3 <= elapsed < 3.0 and got.on_time == [] and got.late == []


def test_lost_messages_are_recorded_and_not_waited_for():
    transport = FakeTransport(LinkModel(loss=1.0))
    inbox = _inbox(transport)
    _alive(transport, 11)
    size = transport.deliver(11, "000000", 0)
    got, elapsed = _collect(inbox, "000000", 1.0)
    assert elapsed < 0.5 and got.lost == ["11"] and got.late == [] and got.link_bytes == size
    assert inbox.heard == {data_key(SCENARIO, 11)}


def test_without_a_link_model_a_message_stamped_after_the_deadline_is_late_and_counted_once():
    transport = FakeTransport()
    inbox = _inbox(transport)
    _alive(transport, 11)
    deadline = time.time_ns() + 10**9
    transport.deliver(11, "000000", 0, sent_ns=deadline + 1)  # arrived 1 ns after the deadline
    got = inbox.collect("000000", deadline, True, POSE)
    assert got.on_time == [] and got.late == ["11"] and inbox.late == 1 and inbox.checker.checked == []
    transport.deliver(12, "000000", 0)  # for a frame already done: dropped on arrival
    got = inbox.collect("000001", time.time_ns(), True, POSE)
    assert got.on_time == [] and inbox.late == 2


def test_start_collects_in_one_worker_thread():
    import threading

    transport = FakeTransport()
    inbox = _inbox(transport)
    threads = []
    inbox.checker.accept = lambda data, now_ns, pose: threads.append(threading.current_thread()) or \
        SimpleNamespace(header=parse_envelope(data).header)
    for seq, frame in enumerate(("000000", "000001")):
        transport.deliver(11, frame, seq)
        got = inbox.start(frame, time.time_ns() + 10**9, False, POSE).result(timeout=10)
        assert [i.key for i in got.on_time] == [data_key(SCENARIO, 11)]
    inbox.close()
    assert len(threads) == 2 and threads[0] is threads[1] is not threading.main_thread()


# ------------------------------------------- reuse: a sender's newest earlier map stands in

MS = 1_000_000  # ns; FakeTransport stamps a message of seq s with gen_ns = s, so frame clocks below are ages


def _reusing(reuse_ms: float = 200.0, checker=None):
    transport = FakeTransport()
    _alive(transport, 11)
    return transport, FrameInbox(transport, checker or FakeChecker(), OWN, reuse_ms=reuse_ms)


def _late(transport, inbox, frame: str, seq: int, now_ms: float):
    """A frame whose message from 11 arrives 1 ns after its deadline."""
    deadline = time.time_ns() + 10**9
    transport.deliver(11, frame, seq, sent_ns=deadline + 1)
    return inbox.collect(frame, deadline, True, POSE, lambda: int(now_ms * MS))


def _empty(inbox, frame: str, now_ms: float):
    """A frame for which nothing arrives (its deadline is now: no waiting)."""
    return inbox.collect(frame, time.time_ns(), True, POSE, lambda: int(now_ms * MS))


def _reused(got) -> list[int]:
    return [a.header.seq for a in got.reused]


def test_a_late_message_is_reused_by_the_next_frame_not_by_its_own_and_checked_once_when_needed():
    transport, inbox = _reusing()
    got = _late(transport, inbox, "000000", 0, now_ms=0)
    assert got.late == ["11"] and got.reused == [] and inbox.checker.checked == []  # the late rule holds for its frame
    got = _empty(inbox, "000001", now_ms=100)
    assert _reused(got) == [0] and got.reused_age_ms == {"11": 100.0}
    assert inbox.checker.checked == [100 * MS]  # checked when needed, at that frame's clock
    assert inbox.missing(got.on_time) == [data_key(SCENARIO, 11)]  # no message for this frame: still missing
    got = _empty(inbox, "000002", now_ms=200)  # still young enough: the accepted map again, not checked again
    assert _reused(got) == [0] and got.reused_age_ms == {"11": 200.0} and len(inbox.checker.checked) == 1
    assert _empty(inbox, "000003", now_ms=201).reused == []  # older than reuse_ms


def test_no_reuse_when_too_old_when_off_or_when_the_sender_is_dead():
    transport, inbox = _reusing(reuse_ms=200.0)
    _late(transport, inbox, "000000", 0, now_ms=0)
    assert _empty(inbox, "000001", now_ms=250).reused == [] and inbox.checker.checked == []  # too old: never checked
    assert inbox.held == {}  # and let go: it only gets older
    transport, inbox = _reusing(reuse_ms=0.0)
    _late(transport, inbox, "000000", 0, now_ms=0)
    assert _empty(inbox, "000001", now_ms=100).reused == [] and inbox.held == {} and inbox.newest == {}
    transport, inbox = _reusing()
    _late(transport, inbox, "000000", 0, now_ms=0)
    transport.mark(data_key(SCENARIO, 11), alive=False)
    assert _empty(inbox, "000001", now_ms=100).reused == [] and inbox.checker.checked == []


def test_an_on_time_message_is_kept_and_a_sender_with_a_map_for_the_frame_is_not_reused():
    transport, inbox = _reusing()
    _alive(transport, 12)
    transport.deliver(11, "000000", 0)
    transport.deliver(12, "000000", 0)
    got = inbox.collect("000000", time.time_ns() + 10**9, True, POSE, lambda: 0)
    assert len(got.accepted) == 2 and got.reused == []
    transport.deliver(12, "000001", 100 * MS)  # 12 is on time for frame 1, 11 sends nothing
    got = inbox.collect("000001", time.time_ns() + 10**9, False, POSE, lambda: 100 * MS)
    assert [a.header.sender for a in got.accepted] == [12] and [a.header.sender for a in got.reused] == [11]
    assert len(inbox.checker.checked) == 3  # each message once; the reused one was checked on time


def test_the_newest_candidate_wins_and_a_rejected_one_is_checked_once_then_the_older_map_stands_in():
    class RejectsSeq1(FakeChecker):
        def accept(self, data, now_ns, receiver_pose):
            ok = super().accept(data, now_ns, receiver_pose)
            if ok.header.seq == 1 * MS:
                self.rejections["bad"] += 1
                return None
            return ok

    for checker, expect in ((FakeChecker(), 1 * MS), (RejectsSeq1(), 0)):
        transport, inbox = _reusing(checker=checker)
        transport.deliver(11, "000000", 0)
        inbox.collect("000000", time.time_ns() + 10**9, True, POSE, lambda: 0)  # on time: kept
        _late(transport, inbox, "000001", 1 * MS, now_ms=100)  # newer, late: held
        assert _reused(_empty(inbox, "000002", now_ms=150)) == [expect]
        assert _reused(_empty(inbox, "000003", now_ms=160)) == [expect]
        assert len(checker.checked) == 2 and sum(checker.rejections.values()) == (expect == 0)


def test_messages_of_a_skipped_frame_or_of_a_done_one_are_held_not_leaked():
    transport, inbox = _reusing()
    _alive(transport, 12)
    transport.deliver(11, "000001", 100 * MS)  # in while frame 0 is processed: pending for frame 1
    inbox.collect("000000", time.time_ns(), True, POSE, lambda: 0)
    inbox.skip("000001")  # the receiver is a frame behind
    assert inbox.pending == {} and inbox.late == 0  # nothing waited for a skipped frame's messages: not late
    transport.deliver(12, "000001", 100 * MS)  # arrives after its frame was skipped: held too
    got = _empty(inbox, "000002", now_ms=250)
    assert got.reused_age_ms == {"11": 150.0, "12": 150.0} and inbox.late == 0
    transport.deliver(11, "000002", 200 * MS)  # after frame 2 was done: late, and held for frame 3
    got = _empty(inbox, "000003", now_ms=300)
    assert inbox.late == 1 and got.reused_age_ms == {"11": 100.0, "12": 200.0}
    assert len(inbox.checker.checked) == 3  # each message once
