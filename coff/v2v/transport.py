"""Eclipse Zenoh transport in peer mode on loopback: publish bytes, receive them in a queue.

Multicast scouting is off so nothing leaves the machine; peers find each other only through
the listen/connect endpoints given.  A sender also holds a liveliness token on
``<key>/alive`` so a receiver learns at once when a sender appears or dies.
"""
from __future__ import annotations

import json
import logging
import queue
import threading
import time

import zenoh

from coff.v2v.link import LinkModel, ShapedInbox
from coff.v2v.received import Received

log = logging.getLogger("coff.v2v.transport")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_KEY_TEMPLATE = "coff/v2v/{scenario}/{cav}"
_LOOPBACK_PREFIXES = ("tcp/127.", "tcp/localhost:", "tcp/[::1]:", "udp/127.", "udp/localhost:")


def data_key(scenario: str, cav_id: int | str, template: str = DEFAULT_KEY_TEMPLATE) -> str:
    """Key expression a sender publishes on (default ``coff/v2v/<scenario>/<cav_id>``)."""
    return template.format(scenario=scenario, cav=cav_id)


def alive_key(key: str) -> str:
    return f"{key}/alive"


def check_endpoints(endpoints: list[str], allow_remote: bool, flag: str | None = None) -> None:
    """Refuse a non-loopback endpoint unless ``allow_remote``; ``flag`` names the option in the error."""
    for ep in endpoints:
        if not allow_remote and not ep.startswith(_LOOPBACK_PREFIXES):
            if flag:
                raise ValueError(f"{flag} {ep}: not a loopback endpoint (tcp/127.x.x.x:PORT); "
                                 "pass --allow-remote to use it")
            raise ValueError(f"endpoint {ep!r} is not loopback; pass allow_remote=True (--allow-remote) to use it")


def zenoh_config(listen: list[str], connect: list[str], allow_remote: bool = False) -> zenoh.Config:
    """Peer-mode config with explicit endpoints only (no multicast or gossip discovery)."""
    check_endpoints(list(listen) + list(connect), allow_remote)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


class Liveliness:
    """Which peers hold a liveliness token now (``alive``) and which ever did (``seen``).

    Kept apart from the Zenoh session so the bookkeeping can be driven (and tested) without one.
    """

    def __init__(self):
        self.alive: set[str] = set()  # keys (without /alive) of peers holding a liveliness token
        self.seen: set[str] = set()  # every peer key that was ever alive; a dead one stays here
        self.alive_changed = threading.Condition()

    def mark(self, key: str, alive: bool) -> None:
        """A peer's token appeared (``alive``) or disappeared: update the sets and wake waiters."""
        with self.alive_changed:
            if alive:
                self.alive.add(key)
                self.seen.add(key)
                log.info("sender %s is alive", key)
            else:
                self.alive.discard(key)
                log.warning("sender %s went away", key)
            self.alive_changed.notify_all()


class Transport(Liveliness):
    """A Zenoh session: publishers, a subscriber feeding a queue, liveliness of peers.

    With ``link`` the queue is a :class:`~coff.v2v.link.ShapedInbox`: what arrives on loopback is
    held back until the modelled channel would have delivered it, or dropped as lost.
    """

    def __init__(self, listen: list[str] = (), connect: list[str] = (), allow_remote: bool = False,
                 link: LinkModel | None = None):
        config = zenoh_config(listen, connect, allow_remote)  # a bad endpoint fails before anything opens
        super().__init__()
        self.session = zenoh.open(config)
        self.inbox: queue.Queue[Received] | ShapedInbox = queue.Queue() if link is None else ShapedInbox(link)
        self._declared: list = []

    def publisher(self, key: str):
        """Reliable publisher that blocks instead of dropping when the link queue is full."""
        pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                             reliability=zenoh.Reliability.RELIABLE)
        self._declared.append(pub)
        return pub

    def announce(self, key: str) -> None:
        """Hold a liveliness token for ``key`` until this transport closes (or the process dies)."""
        self._declared.append(self.session.liveliness().declare_token(alive_key(key)))

    def wait_for_subscriber(self, pub, timeout_s: float) -> bool:
        """Block until some subscriber matches ``pub`` (or timeout); True when one does."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if pub.matching_status.matching:
                return True
            time.sleep(0.02)
        return False

    def subscribe(self, key_expr: str) -> None:
        """Queue every sample matching ``key_expr`` in :attr:`inbox` with its arrival (or send) time."""
        def on_sample(sample) -> None:
            self.inbox.put(Received(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
        self._declared.append(self.session.declare_subscriber(key_expr, on_sample))

    def watch_liveliness(self, key_expr: str) -> None:
        """Track which peers matching ``key_expr`` (a data key expression) are alive."""
        def on_change(sample) -> None:
            self.mark(str(sample.key_expr).removesuffix("/alive"), sample.kind == zenoh.SampleKind.PUT)
        self._declared.append(self.session.liveliness().declare_subscriber(alive_key(key_expr), on_change,
                                                                           history=True))

    def close(self) -> None:
        """Undeclare everything and close the session (an open session can hang interpreter exit)."""
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:  # already gone with the session; nothing left to release
                pass
        self._declared.clear()
        self.session.close()

    def __enter__(self) -> "Transport":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
