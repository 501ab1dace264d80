"""The receiver's inbox: messages filed by frame, and the late rule that decides what a frame gets.

A frame is fused with the messages that arrived by its deadline (capture + ``budget_ms``) and
passed the checks; later ones are dropped for that frame and counted late.  A live sender with no
map for the frame may be stood in for by its newest earlier one, while that is at most ``reuse_ms``
old.  docs/v2v.md states the rules; :class:`~coff.v2v.link.ShapedInbox` lets the receiver know what
cannot arrive in time.
"""
from __future__ import annotations

import logging
import queue
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from coff.v2v.checks import Accepted, MessageChecker
from coff.v2v.link import ShapedInbox
from coff.v2v.message import MessageHeader, Rejected, parse_envelope
from coff.v2v.transport import Received, Transport

log = logging.getLogger("coff.v2v.nodes")


@dataclass
class FrameMessages:
    """What one frame got from the senders by its deadline, and what missed it (sender ids)."""

    checked: list[tuple[Received, Accepted | None, float]] = field(default_factory=list)  # on time: item, result, s
    late: list[str] = field(default_factory=list)  # arrived after the deadline, or on the link to arrive after it
    lost: list[str] = field(default_factory=list)  # lost by the link model
    link_bytes: int = 0  # bytes of this frame's messages that went onto the link: on time, late and lost
    idle: list[tuple[float, float]] = field(default_factory=list)  # perf_counter spans spent waiting for messages
    reused: list[Accepted] = field(default_factory=list)  # earlier maps standing in for senders with none on time
    reused_age_ms: dict[str, float] = field(default_factory=dict)  # sender id -> age of its reused map
    reuse_verify_s: float = 0.0  # checking held-back late messages before reusing them

    @property
    def on_time(self) -> list[Received]:
        return [item for item, _, _ in self.checked]

    @property
    def accepted(self) -> list[Accepted]:
        return [ok for _, ok, _ in self.checked if ok is not None]


class FrameInbox:
    """Files arriving messages by frame; hands each frame what passed the checks by its deadline.

    The late rule (docs/v2v.md): a frame is fused with the messages that arrived by its deadline
    (capture + ``budget_ms``) and passed the checks; a message that arrives later is dropped for
    that frame and counted late.  The wait ends as soon as every live sender's message is in, or
    the link model (:class:`~coff.v2v.link.ShapedInbox`) says the others cannot arrive in time: lost,
    on the link to arrive after the deadline, or not sent yet while the channel is busy past it.

    ``transport`` is anything with ``inbox`` (a queue of :class:`Received`, or a ShapedInbox) and the
    :class:`~coff.v2v.transport.Liveliness` sets; ``known`` are the sender keys expected from the
    start (the dataset's other cavs).  All checker calls run in the caller's thread (:meth:`collect`)
    or in the inbox's one worker thread (:meth:`start`), never both at once.

    Reuse (``reuse_ms`` > 0): per sender key the inbox keeps its newest on-time :class:`Accepted` and
    holds its newest message that missed its frame (late, or for a frame :meth:`skip` left out;
    unchecked, and only while newer than the accepted one).  A held message is checked only when a
    later frame needs it, and is let go then, so the checker sees each message once (its replay
    check would refuse a second look).  Memory: at most one map and one message per sender.
    """

    def __init__(self, transport: Transport, checker: MessageChecker, own_key: str, known=(), reuse_ms: float = 0.0):
        self.transport, self.checker, self.own_key = transport, checker, own_key
        self.known: set[str] = set(known) - {own_key}
        self.reuse_ms = reuse_ms
        self.heard: set[str] = set()  # keys that delivered a well-formed message at least once
        self.pending: dict[str, list[Received]] = {}
        self.lost: dict[str, list[Received]] = {}  # frame -> messages the link model lost
        self.done: set[str] = set()
        self.skipped: set[str] = set()  # frames the receiver left out to catch up (a subset of done)
        self.late = 0  # messages dropped as late over the run
        self.newest: dict[str, Accepted] = {}  # sender key -> its newest message accepted on time
        self.held: dict[str, tuple[MessageHeader, Received]] = {}  # sender key -> newer late message, unchecked
        self._pool: ThreadPoolExecutor | None = None

    def _header_of(self, item: Received) -> MessageHeader | None:
        try:
            return parse_envelope(item.data, self.checker.cfg.limits).header
        except Rejected:
            return None

    def _frame_of(self, item: Received) -> str | None:
        header = self._header_of(item)
        return None if header is None else header.frame

    def _file(self, item: Received, receiver_pose: np.ndarray) -> None:
        if item.key == self.own_key:
            return
        header = self._header_of(item)
        if header is None:
            self.checker.accept(item.data, 0, receiver_pose)  # counted and logged under its reason
            return
        self.heard.add(item.key)
        if header.frame in self.done:
            if header.frame not in self.skipped:  # a skipped frame waited for nothing: not late
                self.late += 1
                log.warning("message from %s for frame %s arrived after that frame was done", item.key, header.frame)
            self._hold(item, header)
            return
        self.pending.setdefault(header.frame, []).append(item)

    def _hold(self, item: Received, header: MessageHeader | None = None) -> None:
        """Keep a message that missed its frame for reuse, if it is the sender's newest (one per sender)."""
        header = header or self._header_of(item)
        if self.reuse_ms <= 0 or header is None:
            return
        if _newer(header, self._held_header(item.key), self._newest_header(item.key)):
            self.held[item.key] = (header, item)

    def _held_header(self, key: str) -> MessageHeader | None:
        return self.held[key][0] if key in self.held else None

    def _newest_header(self, key: str) -> MessageHeader | None:
        return self.newest[key].header if key in self.newest else None

    def _drain(self, receiver_pose: np.ndarray) -> None:
        """File everything that has arrived, and what the link model lost."""
        try:
            while True:
                self._file(self.transport.inbox.get_nowait(), receiver_pose)
        except queue.Empty:
            pass
        for item in self.transport.inbox.take_lost() if isinstance(self.transport.inbox, ShapedInbox) else ():
            frame = self._frame_of(item)
            if frame is not None and frame not in self.done and item.key != self.own_key:
                self.heard.add(item.key)
                self.lost.setdefault(frame, []).append(item)

    def _check_arrived(self, frame: str, deadline_ns: int, receiver_pose, now_ns, got: FrameMessages) -> None:
        """Check this frame's messages that arrived by the deadline; set the later ones aside as late."""
        for item in self.pending.pop(frame, []):
            got.link_bytes += len(item.data)
            if item.recv_ns > deadline_ns:
                got.late.append(_sender_id(item.key))
                self.late += 1
                self._hold(item)  # for a later frame: never for this one (see _reuse)
                continue
            t0 = time.perf_counter()
            ok = self.checker.accept(item.data, now_ns(), receiver_pose)
            got.checked.append((item, ok, time.perf_counter() - t0))

    def _in_flight(self, frame: str) -> list[Received]:
        inbox = self.transport.inbox
        return [i for i in inbox.in_flight() if self._frame_of(i) == frame] if isinstance(inbox, ShapedInbox) else []

    def _settled(self, frame: str, deadline_ns: int, got: FrameMessages) -> bool:
        """Every live sender's message is in, late or lost, or cannot reach the deadline on the link."""
        with self.transport.alive_changed:
            expected = self.transport.alive - {self.own_key}
        waiting = expected - {i.key for i in got.on_time} - {i.key for i in self.lost.get(frame, [])}
        waiting -= {k for k in waiting if _sender_id(k) in got.late}
        if not waiting:
            return True
        inbox = self.transport.inbox
        if not isinstance(inbox, ShapedInbox):
            return False
        flying = {i.key: i.recv_ns for i in self._in_flight(frame)}
        nothing_new = inbox.earliest_arrival_ns() > deadline_ns  # the channel is busy past the deadline
        return all(flying[k] > deadline_ns if k in flying else nothing_new for k in waiting)

    def collect(self, frame: str, deadline_ns: int, wait: bool, receiver_pose: np.ndarray,
                now_ns=time.time_ns) -> FrameMessages:
        """``frame``'s messages by ``deadline_ns`` (wall clock), checked at ``now_ns()``; waits per the late rule."""
        got = FrameMessages()
        while True:
            self._drain(receiver_pose)
            self._check_arrived(frame, deadline_ns, receiver_pose, now_ns, got)
            remaining_s = (deadline_ns - time.time_ns()) / 1e9
            if not wait or remaining_s <= 0 or self._settled(frame, deadline_ns, got):
                break
            t0 = time.perf_counter()
            try:  # short polls: a sender may die, or the link may lose what it waits for
                self._file(self.transport.inbox.get(timeout=min(remaining_s, 0.01)), receiver_pose)
            except queue.Empty:
                pass
            got.idle.append((t0, time.perf_counter()))
        self._drain(receiver_pose)
        self._check_arrived(frame, deadline_ns, receiver_pose, now_ns, got)
        for item in self._in_flight(frame):  # counted in self.late when they arrive
            got.late.append(_sender_id(item.key))
            got.link_bytes += len(item.data)
        for item in self.lost.pop(frame, []):
            got.lost.append(_sender_id(item.key))
            got.link_bytes += len(item.data)
        self._keep_newest(got)
        self._reuse(frame, receiver_pose, now_ns, got)
        self.done.add(frame)
        return got

    def skip(self, frame: str) -> None:
        """The receiver leaves ``frame`` out to catch up: it is done, its messages are held for reuse."""
        self.done.add(frame)
        self.skipped.add(frame)
        for item in self.pending.pop(frame, []):
            self._hold(item)
        self.lost.pop(frame, None)

    def _keep_newest(self, got: FrameMessages) -> None:
        """Remember each sender's newest on-time map; a held late message no newer than it is dropped."""
        if self.reuse_ms <= 0:
            return
        for item, ok, _ in got.checked:
            if ok is None or not _newer(ok.header, self._newest_header(item.key)):
                continue
            self.newest[item.key] = ok
            if item.key in self.held and not _newer(self._held_header(item.key), ok.header):
                del self.held[item.key]

    def _reuse(self, frame: str, receiver_pose: np.ndarray, now_ns, got: FrameMessages) -> None:
        """Each live sender without an accepted map for ``frame`` gets its newest earlier one, if young enough."""
        if self.reuse_ms <= 0:
            return
        with self.transport.alive_changed:
            alive = set(self.transport.alive) - {self.own_key}  # a dead sender's last map is never reused
        fresh = {item.key for item, ok, _ in got.checked if ok is not None}
        now = now_ns()
        for key in sorted(alive - fresh, key=_sender_order):
            accepted = self._newest_usable(key, frame, now, receiver_pose, got)
            if accepted is not None:
                got.reused.append(accepted)
                got.reused_age_ms[str(accepted.header.sender)] = round((now - accepted.header.gen_ns) / 1e6, 3)

    def _newest_usable(self, key: str, frame: str, now: int, receiver_pose, got: FrameMessages) -> Accepted | None:
        """``key``'s newest map at most ``reuse_ms`` old at ``now``: a held late message checked now, or the
        newest on-time one.  This frame's own late message stays held: the late rule refused it here."""
        held = self.held.get(key)
        if held is not None and held[0].frame != frame:
            del self.held[key]  # checked at most once, whatever the outcome
            if self._young(held[0], now):  # else never again: ages only grow
                t0 = time.perf_counter()
                ok = self.checker.accept(held[1].data, now, receiver_pose)  # a rejection is counted there
                got.reuse_verify_s += time.perf_counter() - t0
                if ok is not None:
                    self.newest[key] = ok  # held messages are newer than the on-time one
        accepted = self.newest.get(key)
        return accepted if accepted is not None and self._young(accepted.header, now) else None

    def _young(self, header: MessageHeader, now: int) -> bool:
        return (now - header.gen_ns) / 1e6 <= self.reuse_ms

    def start(self, frame: str, deadline_ns: int, wait: bool, receiver_pose: np.ndarray,
              now_ns=time.time_ns) -> Future:
        """:meth:`collect` in the inbox's one worker thread (a Future), so the own encode runs meanwhile."""
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="coff-inbox")
        return self._pool.submit(self.collect, frame, deadline_ns, wait, receiver_pose, now_ns)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def senders(self) -> set[str]:
        """Every sender key this receiver knows: from the dataset, ever alive, or ever heard.

        Not only the live ones: a sender that died (its liveliness token went away) is still
        expected, so it shows as missing on every later frame.
        """
        with self.transport.alive_changed:
            seen = set(self.transport.seen) | set(self.transport.alive)
        return (self.known | seen | self.heard) - {self.own_key}

    def missing(self, frame_items: list[Received]) -> list[str]:
        """Known senders (:meth:`senders`) with no message among ``frame_items``, in sender-id order."""
        return sorted(self.senders() - {m.key for m in frame_items}, key=_sender_order)


def _newer(header: MessageHeader, *than: MessageHeader | None) -> bool:
    """``header`` was generated after each of ``than`` (None: nothing to beat)."""
    return all(t is None or (header.gen_ns, header.seq) > (t.gen_ns, t.seq) for t in than)


def _sender_id(key: str) -> str:
    return key.rsplit("/", 1)[-1]


def _sender_order(key: str) -> tuple:
    sid = _sender_id(key)
    return (0, int(sid), key) if sid.isdigit() else (1, 0, key)
