"""FrameInbox without a network: which senders a frame waits for and which it reports missing."""
import queue
import time
from types import SimpleNamespace

import numpy as np

from coff.geometry.grid import BEVGrid
from coff.v2v.checks import CheckConfig
from coff.v2v.message import encode_message
from coff.v2v.nodes import FrameInbox
from coff.v2v.transport import Liveliness, Received, data_key

SCENARIO = "town"
OWN = data_key(SCENARIO, 10)
POSE = np.eye(4)


class FakeTransport(Liveliness):
    """What FrameInbox reads from a Transport: the inbox queue and the liveliness sets."""

    def __init__(self):
        super().__init__()
        self.inbox: queue.Queue[Received] = queue.Queue()

    def deliver(self, cav: int, frame: str, seq: int) -> None:
        fmap = np.zeros((2, 4, 4), np.float32)
        data = encode_message(fmap, sender=cav, seq=seq, gen_ns=seq, scenario=SCENARIO, frame=frame,
                              pose=[0, 0, 0, 0, 0, 0], grid=BEVGrid(), model="m")
        self.inbox.put(Received(data_key(SCENARIO, cav), data, time.time_ns()))


def _inbox(transport, known=()):
    return FrameInbox(transport, SimpleNamespace(cfg=CheckConfig()), OWN, known)


def _frame(inbox, transport, frame: str, senders: list[int], seq: int) -> list[str]:
    for cav in senders:
        transport.deliver(cav, frame, seq)
    started = time.monotonic()
    items = inbox.collect(frame, time.monotonic() + 30.0, True, POSE)  # a long budget: must not be waited out
    assert time.monotonic() - started < 5.0, "collect waited for a sender that is not alive"
    assert sorted(int(i.key.rsplit("/", 1)[-1]) for i in items) == sorted(senders)
    return inbox.missing(items)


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
