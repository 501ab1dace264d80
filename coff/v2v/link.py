"""A model of the V2V radio channel, for a kernel without netem: one shared channel, delay, loss.

Every sender's messages share one channel of ``rate_mbps``: a message of B bytes occupies it for
B·8 / rate seconds, starting when it was sent or when the channel is free again, whichever is
later (messages are serialised one after another, as on a shared 802.11p/C-V2X channel).  It then
arrives ``delay_ms`` after its last bit left, or is lost with probability ``loss`` (a seeded draw
per message, in send order).  A lost message still used its airtime: the radio sent it, the
receiver could not decode it.

Two ways to use it:

* :func:`arrival_times` (pure): which of a frame's messages arrive when, for an offline evaluation;
* :class:`ShapedInbox`: the receiver side of a live transport; items put at their send time come
  out of ``get`` at their modelled arrival time (``coff node receiver --link-mbps ...``).
"""
from __future__ import annotations

import heapq
import math
import queue
import threading
import time
from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np

from coff.v2v.received import Received

# the `coff node receiver` flag of each field, so a bad value names what the user typed
LINK_FLAGS = {"rate_mbps": "--link-mbps", "delay_ms": "--link-delay-ms", "loss": "--link-loss"}


@dataclass(frozen=True)
class LinkModel:
    """One shared channel: serialisation at ``rate_mbps``, then ``delay_ms``, lost with ``loss``."""

    rate_mbps: float = 27.0  # the paper's V2V budget: 27 Mbit/s = 337.5 kB per 100 ms frame
    delay_ms: float = 0.0
    loss: float = 0.0  # probability that a message is lost
    seed: int = 0

    def __post_init__(self):
        checks = (("rate_mbps", math.isfinite(self.rate_mbps) and self.rate_mbps > 0, "a finite rate > 0 Mbit/s"),
                  ("delay_ms", math.isfinite(self.delay_ms) and self.delay_ms >= 0, "a finite delay >= 0 ms"),
                  ("loss", 0.0 <= self.loss <= 1.0, "a probability in [0, 1]"))
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(f"{LINK_FLAGS[name]} {getattr(self, name)}: expected {expected}")

    def airtime_s(self, size_bytes: int) -> float:
        """Seconds a message of ``size_bytes`` occupies the channel."""
        return size_bytes * 8 / (self.rate_mbps * 1e6)


class LinkChannel:
    """The channel's state as messages go through it in send order: when it is free, the loss draws."""

    def __init__(self, link: LinkModel):
        self.link = link
        self.free_at = -math.inf  # seconds; the channel starts idle
        self._rng = np.random.default_rng(link.seed)

    def transmit(self, size_bytes: int, send_s: float) -> float | None:
        """Arrival time (s) of a message sent at ``send_s``, or None if it is lost."""
        start = max(send_s, self.free_at)
        self.free_at = start + self.link.airtime_s(size_bytes)
        lost = self.link.loss > 0 and self._rng.random() < self.link.loss  # no draw without loss: same stream
        return None if lost else self.free_at + self.link.delay_ms / 1e3

    def earliest_arrival(self, now_s: float) -> float:
        """The earliest a message not yet sent at ``now_s`` can arrive (an empty one, sent now)."""
        return max(now_s, self.free_at) + self.link.delay_ms / 1e3


def arrival_times(sizes_bytes: Sequence[int], send_times_s: Sequence[float], link: LinkModel) -> list[float | None]:
    """Arrival time (s) of each message on a fresh channel, or None where it is lost; in input order.

    Messages go through the channel in send order (ties keep their input order), so the loss draws
    follow the send order too.
    """
    if len(sizes_bytes) != len(send_times_s):
        raise ValueError(f"arrival_times: {len(sizes_bytes)} sizes but {len(send_times_s)} send times")
    channel = LinkChannel(link)
    arrivals: list[float | None] = [None] * len(sizes_bytes)
    for k in sorted(range(len(sizes_bytes)), key=lambda i: send_times_s[i]):  # sorted() is stable
        arrivals[k] = channel.transmit(int(sizes_bytes[k]), float(send_times_s[k]))
    return arrivals


class ShapedInbox:
    """A transport inbox behind a :class:`LinkModel`: items come out at their modelled arrival.

    ``put`` takes an item as the transport received it (``recv_ns`` = when it was sent onto the
    link: on loopback that is the send time) and queues it on a heap under its arrival time, or
    records it as lost.  ``get`` / ``get_nowait`` release items whose arrival time has passed,
    earliest first, with ``recv_ns`` rewritten to the modelled arrival.  Thread-safe: the Zenoh
    callback puts, the receiver gets.
    """

    def __init__(self, link: LinkModel, clock_ns: Callable[[], int] = time.time_ns):
        self.link, self._clock_ns = link, clock_ns
        self._channel = LinkChannel(link)
        self._heap: list[tuple[int, int, Received]] = []  # (arrival ns, put order, item)
        self._lost: list[Received] = []
        self._count = 0
        self._changed = threading.Condition()

    def put(self, item: Received) -> None:
        """Send ``item`` onto the channel at ``item.recv_ns``."""
        with self._changed:
            arrival = self._channel.transmit(len(item.data), item.recv_ns / 1e9)
            if arrival is None:
                self._lost.append(item)
            else:
                arrival_ns = int(round(arrival * 1e9))
                heapq.heappush(self._heap, (arrival_ns, self._count, replace(item, recv_ns=arrival_ns)))
            self._count += 1
            self._changed.notify_all()

    def get_nowait(self) -> Received:
        """The earliest arrived item; queue.Empty when none has arrived yet."""
        with self._changed:
            if self._heap and self._heap[0][0] <= self._clock_ns():
                return heapq.heappop(self._heap)[2]
            raise queue.Empty

    def get(self, timeout: float | None = None) -> Received:
        """Block until an item arrives (at most ``timeout`` seconds); queue.Empty on timeout."""
        end = None if timeout is None else self._clock_ns() + int(timeout * 1e9)
        with self._changed:
            while True:
                now = self._clock_ns()
                if self._heap and self._heap[0][0] <= now:
                    return heapq.heappop(self._heap)[2]
                if end is not None and now >= end:
                    raise queue.Empty
                wakes = [t for t in (end, self._heap[0][0] if self._heap else None) if t is not None]
                self._changed.wait(timeout=(min(wakes) - now) / 1e9 if wakes else None)  # or a new put

    def empty(self) -> bool:
        """No item has arrived yet (items still on the link do not count)."""
        with self._changed:
            return not (self._heap and self._heap[0][0] <= self._clock_ns())

    def in_flight(self) -> list[Received]:
        """Items still on the link, each with its modelled arrival as ``recv_ns``."""
        with self._changed:
            return [entry[2] for entry in sorted(self._heap)]

    def take_lost(self) -> list[Received]:
        """Items lost since the last call (the link model knows; a real receiver would not)."""
        with self._changed:
            lost, self._lost = self._lost, []
            return lost

    def earliest_arrival_ns(self) -> int:
        """The earliest a message not yet on the link can arrive (the channel may be busy)."""
        with self._changed:
            return int(round(self._channel.earliest_arrival(self._clock_ns() / 1e9) * 1e9))
