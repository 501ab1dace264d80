"""One sample as it came off the wire: what the transport delivers and the link model delays.

Both :mod:`coff.v2v.transport` (which stamps it) and :mod:`coff.v2v.link` (whose ShapedInbox holds
it until its modelled arrival) use it, so it lives below both and neither imports the other back.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class Received:
    """One sample as it came off the wire, stamped on arrival (wall clock, ns)."""

    key: str
    data: bytes
    recv_ns: int
