"""``coff keys gen`` and ``coff node sender|receiver``: thin wrappers over coff.v2v."""
from __future__ import annotations

import argparse
import logging

from coff.fusion.defence import DefenceConfig
from coff.v2v.message import COMPRESSIONS, DEFAULT_COMPRESSION, ENCODINGS
from coff.v2v.share import BROADCAST_ENCODING, BROADCAST_SELECT
from coff.model.runtime import add_backend_argument
from coff.v2v.transport import DEFAULT_ENDPOINT, DEFAULT_KEY_TEMPLATE


def add_commands(subparsers) -> None:
    """Register ``keys`` and ``node`` on the ``coff`` parser."""
    keys = subparsers.add_parser("keys", help="ECDSA P-256 keys for V2V message signing")
    keys_sub = keys.add_subparsers(dest="keys_command", required=True)
    gen = keys_sub.add_parser("gen", help="write <id>.key private keys and trust/<id>.pem public keys")
    gen.add_argument("--ids", type=int, nargs="+", required=True, help="vehicle (cav) ids")
    gen.add_argument("--out", required=True, help="output directory")
    gen.add_argument("--overwrite", action="store_true",
                     help="replace keys that exist already (otherwise gen refuses and writes nothing)")
    gen.set_defaults(func=_keys_gen)

    node = subparsers.add_parser("node", help="run one vehicle as a V2V process over Zenoh")
    node_sub = node.add_subparsers(dest="node_command", required=True)
    sender = node_sub.add_parser("sender", help="replay one agent's frames and publish its feature maps")
    _common(sender, default_listen=[], default_connect=[DEFAULT_ENDPOINT])
    sender.add_argument("--key", required=True, help="this vehicle's private key PEM (from coff keys gen)")
    sender.add_argument("--rate", type=float, default=10.0, help="replay rate, Hz")
    sender.add_argument("--encoding", choices=ENCODINGS, default=BROADCAST_ENCODING,
                        help=f"payload encoding (default {BROADCAST_ENCODING}; full maps: sparse16)")
    sender.add_argument("--compression", choices=COMPRESSIONS, default=DEFAULT_COMPRESSION)
    sender.add_argument("--select", metavar="SCORE[:MARGIN]", default=BROADCAST_SELECT,
                        help="send only the occupied cells within MARGIN cells (default 2) of where this vehicle's "
                             f"own head scores a car >= SCORE (docs/wire-format.md; default {BROADCAST_SELECT}; "
                             "all: every occupied cell)")
    sender.add_argument("--wait-subscriber", type=float, default=30.0,
                        help="seconds to wait for a receiver before replaying")
    sender.set_defaults(func=_sender)

    receiver = node_sub.add_parser("receiver", help="fuse the sender maps that arrive in time and detect")
    _common(receiver, default_listen=[DEFAULT_ENDPOINT], default_connect=[])
    receiver.add_argument("--trust", required=True, help="trust store: directory of <sender_id>.pem")
    receiver.add_argument("--out", required=True, help="writes predictions/<timestamp>.json and stats.jsonl")
    receiver.add_argument("--budget-ms", type=float, default=60.0,
                          help="deadline after capture: later messages are dropped for the frame (the rest of "
                               "the 100 ms frame is the receiver's own fusion and head)")
    receiver.add_argument("--rate", type=float, default=10.0,
                          help="replay rate on the wall clock, Hz; when the receiver is behind by a whole frame it "
                               "skips one (0: back to back; --clock frame is never paced)")
    receiver.add_argument("--reuse-ms", type=float, default=200.0,
                          help="a live sender with no map for a frame by the deadline is fused with its newest "
                               "earlier map while that is at most this old (0: off; capped at --window-ms)")
    receiver.add_argument("--window-ms", type=float, default=200.0, help="oldest accepted message age")
    receiver.add_argument("--future-ms", type=float, default=40.0, help="accepted clock skew ahead of now")
    receiver.add_argument("--range-m", type=float, default=70.0, help="plausible sender distance")
    receiver.add_argument("--value-bound", type=float, default=None,
                          help="max |feature| accepted (default: 4 x p99.99 of the own non-zero features)")
    receiver.add_argument("--score-threshold", type=float, default=0.1)
    receiver.add_argument("--overwrite", action="store_true", help="replace an earlier run's stats and predictions in --out")
    receiver.add_argument("--defence", choices=("on", "off"), default="on",
                          help="drop senders whose map is no LiDAR scan and boxes the receiver's rays see through")
    receiver.add_argument("--wait-senders", type=int, default=0,
                          help="lock-step start: wait until this many senders are alive")
    # the link model (coff.v2v.link) is off unless one of these is given; the others keep their defaults
    receiver.add_argument("--link-mbps", type=float, default=None,
                          help="model one shared channel of this rate between the senders and this receiver "
                               "(default with any --link-* flag: 27)")
    receiver.add_argument("--link-delay-ms", type=float, default=None, help="link model: delay after serialisation")
    receiver.add_argument("--link-loss", type=float, default=None, help="link model: probability a message is lost")
    receiver.set_defaults(func=_receiver)


def _common(p: argparse.ArgumentParser, default_listen: list[str], default_connect: list[str]) -> None:
    p.add_argument("--data", required=True, help="OPV2V-layout dataset root")
    p.add_argument("--split", default="test")
    p.add_argument("--scenario", required=True)
    p.add_argument("--cav", type=int, required=True, help="this vehicle's cav id")
    p.add_argument("--frames", type=int, default=None, help="only the first N frames")
    p.add_argument("--clock", choices=("wall", "frame"), default="wall",
                   help="wall: time.time_ns(); frame: frame index x 100 ms (deterministic lock-step)")
    p.add_argument("--listen", nargs="*", default=default_listen, help="Zenoh endpoints, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--connect", nargs="*", default=default_connect, help="Zenoh endpoints to connect to")
    p.add_argument("--key-expr", default=DEFAULT_KEY_TEMPLATE, help="key template with {scenario} and {cav}")
    p.add_argument("--allow-remote", action="store_true", help="allow non-loopback endpoints")
    # every vehicle of the fleet runs the network of its fusion method; the wire carries sender-frame maps,
    # so the shipped weights are those trained with `align: features` (docs/training.md)
    # coff.v2v.nodes.FUSIONS, written out so that parsing does not import the node runtime (a test compares)
    p.add_argument("--fusion", choices=("ego", "fcooper", "coff", "attfuse"), default="coff",
                   help="the fleet's fusion method (receiver: how it fuses; both: whose shipped weights run)")
    p.add_argument("--weights", default=None,
                   help="detector weights name or checkpoint (default: the shipped weights of --fusion)")
    p.add_argument("--device", default="cpu")
    add_backend_argument(p)
    p.add_argument("--log-level", default="INFO")


def _keys_gen(args) -> int:
    from coff.v2v.keys import generate_keys

    paths = generate_keys(args.ids, args.out, overwrite=args.overwrite)
    print(f"wrote {len(paths)} private keys to {args.out} and public keys to {args.out}/trust")
    return 0


def _logging(args) -> None:
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")


def _weights(args) -> str:
    """--weights, or the shipped weights of the fleet's --fusion method."""
    from coff.v2v.share import BROADCAST_WEIGHTS

    return args.weights or BROADCAST_WEIGHTS[args.fusion]


def _sender(args) -> int:
    from coff.v2v.nodes import SenderConfig, run_sender

    _logging(args)
    run_sender(SenderConfig(
        data=args.data, split=args.split, scenario=args.scenario, cav=args.cav, key=args.key, rate=args.rate,
        encoding=args.encoding, compression=args.compression, select=args.select, listen=args.listen,
        connect=args.connect, frames=args.frames, clock=args.clock, weights=_weights(args), device=args.device,
        key_template=args.key_expr, wait_subscriber_s=args.wait_subscriber, allow_remote=args.allow_remote))
    return 0


def _link(args):
    """The link model of the --link-* flags, or None when none is given (a bad value: ValueError naming it)."""
    from coff.v2v.link import LinkModel

    given = {name: value for name, value in (("rate_mbps", args.link_mbps), ("delay_ms", args.link_delay_ms),
                                             ("loss", args.link_loss)) if value is not None}
    return LinkModel(**given) if given else None


def _receiver(args) -> int:
    from coff.v2v.checks import CheckConfig
    from coff.v2v.nodes import ReceiverConfig, run_receiver

    link = _link(args)  # before the logging set-up and anything slow
    _logging(args)
    checks = CheckConfig(window_ms=args.window_ms, future_ms=args.future_ms, max_range_m=args.range_m,
                         value_bound=args.value_bound)
    n = run_receiver(ReceiverConfig(
        data=args.data, split=args.split, scenario=args.scenario, cav=args.cav, trust=args.trust, out=args.out,
        fusion=args.fusion, budget_ms=args.budget_ms, rate=args.rate, reuse_ms=args.reuse_ms,
        listen=args.listen, connect=args.connect,
        frames=args.frames, clock=args.clock, weights=_weights(args), device=args.device,
        score_threshold=args.score_threshold, key_template=args.key_expr, wait_senders=args.wait_senders,
        checks=checks, allow_remote=args.allow_remote, overwrite=args.overwrite,
        defence=DefenceConfig(enabled=args.defence == "on"), link=link))
    print(f"receiver processed {n} frames; stats in {args.out}/stats.jsonl")
    return 0
