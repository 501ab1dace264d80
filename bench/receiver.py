"""Receiver real time (issues #20, #27): the V2V receiver's own work per frame with 1-3 senders, stage by stage.

After ``make demo`` (which makes .venv), on an idle machine; the data is the ``make bench`` set::

    .venv/bin/coff simulate --scenario mix --lidar vlp16 --senders 3 --scenarios 3 --frames 3 --split test \\
        --seed 7 --out bench_data
    .venv/bin/python bench/receiver.py --data bench_data --split test --fusions fcooper coff --threads 2 \\
        --backend compare --grid 360

(``--grid 360`` widens weights trained on the front grid to the 360-degree one; it changes nothing for
weights already on it; the output names the grid that ran, ``grid of the weights``.  A message of the
full 128 channels on the 360-degree grid is more elements than ``coff.v2v.message.Limits.max_elements``
and is refused as ``oversize``: weights without a wire codec stop there with that said; those with
one, e.g. ``--weights fcooper_c32``, send 32.)

Targets (issue #27: idle machine, 2 threads, the nodes' shipped weights on the 360-degree grid, the
default message), printed beside the figures in the last table:

* the receiver's own work <= 45 ms with one sender and <= 65 ms with three, p90 <= 1.2 x the median;
* the dense network part (``dense``: extractor + codec restore + RPN and head, the calls that
  ``coff.model.runtime.accelerate`` can hand to a runtime) >= 2.5 x faster than eager torch in the same run.

``--backend`` runs the detector's dense parts on one backend (auto, torch, onnxruntime, openvino;
``coff.model.runtime``); ``compare`` runs eager torch AND the fastest installed runtime (what ``auto``
takes) in the same run, interleaved frame by frame (the order alternates), on the same signed
messages (made once by the first backend's sender maps), and adds a table of ratios
``torch median / backend median`` per stage.  Without torch in the run there is no ratio.

Each frame goes through the receiver node's own frame function (``coff.v2v.nodes._receive_frame``)
on a fake transport whose inbox already holds every sender's real signed message (the sender's
map from the same shipped detector, ``encode_message`` with the node's default encoding), checked
by a ``MessageChecker`` exactly as the node does (frame clock, calibrated value bound).  The
messages are there at capture, so nothing is waited for: ``own work`` is the receiver's work
alone, capture to boxes = own encode + decode/verify (after the encode; with --verify-in-worker
beside it, in the inbox's worker, and only what is left after the encode counts) + warp + fusion +
RPN + head + NMS.  The
columns are the node's ``latency_ms`` keys in stats.jsonl; the free-space defence runs after the
boxes and is shown apart (``defence``).  ``dense`` is timed around the detector's installed callables
(``backbone.forward``, ``codec.restore_map``; whatever the backend put there, so the path is unchanged)
plus the node's ``rpn_head``.  Medians and p90 over frames x repeats, the first frame of each run
(the runtime's export or cache load; with ``--precision int8`` the first 8, which calibrate the int8
parts) discarded as warm-up.

Another table puts the same messages on the link model (coff.v2v.link.arrival_times, 27 Mbit/s by
default): every sender sends when its own encode is done (the receiver's median own encode: the
same network) and the table says when the messages arrive and how many make the receiver's
default deadline (capture + ReceiverConfig.budget_ms).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import queue
import subprocess
import tempfile
import time
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
from tqdm import tqdm

from coff.data.opv2v import OPV2VDataset
from coff.fusion.defence import DefenceConfig
from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import matrix_to_pose
from coff.model.detector import load_detector
from coff.model.export import warm_up_calls
from coff.model.runtime import BACKENDS, PRECISIONS, accelerate, backend_of, keep_freed_memory, resolve_backend
from coff.v2v.checks import CheckConfig, MessageChecker, ReceiverSpec, feature_bound
from coff.v2v.keys import TrustStore, generate_private_key
from coff.v2v.link import LinkModel, arrival_times
from coff.v2v.message import DEFAULT_COMPRESSION, encode_message
from coff.v2v.share import (BROADCAST_ENCODING, BROADCAST_SELECT, BROADCAST_WEIGHTS, codec_name, compose,
                            sender_message)
from coff.v2v.nodes import FRAME_PERIOD_NS, Clock, FrameInbox, ReceiverConfig, _encode, _receive_frame
from coff.v2v.transport import Liveliness, Received, data_key

STAGES = ("encode", "decode_verify", "verify_after_encode", "warp", "fuse", "rpn_head", "nms", "own_work", "defence")
TITLES = ("own encode", "decode+verify (all)", "verify after encode", "warp", "fusion", "RPN+head", "NMS/decode",
          "**own work**", "defence")
COLUMNS, HEADINGS = STAGES + ("dense",), TITLES + ("dense parts",)  # dense: DenseTimer + rpn_head
BENCH_BACKENDS = BACKENDS + ("compare",)
TARGET_OWN_MS = {1: 45.0, 3: 65.0}  # issue #27: the receiver's own work, median
TARGET_P90 = 1.2  # p90 <= 1.2 x median
TARGET_DENSE_X = 2.5  # dense parts >= 2.5 x faster than eager torch, same run


def bench_backends(choice: str, precision: str = "fp32") -> list[str]:
    """The backends one run times, as labels ("auto", "openvino bf16", ...): ``compare`` = eager torch and
    ``auto`` (each part on the runtime it times faster); ``precision`` applies to the runtimes."""
    suffix = "" if precision == "fp32" else f" {precision}"
    if choice != "compare":
        return [choice if choice == "torch" else choice + suffix]
    fastest = resolve_backend("auto")  # warns once when no runtime imports: then torch alone, no ratio
    return ["torch"] if fastest == "torch" else ["torch", fastest + suffix]


class DenseTimer:
    """Seconds in a detector's dense parts (extractor, the message's codec calls) since the last :meth:`take`.

    Wraps whatever callable is installed on the instance (eager torch's method or the runtime's hook), so
    the detector runs the same path; ``head`` is left alone (``coff.v2v.share.cell_scores`` looks at it)
    and timed by the node itself (``rpn_head``) or by the caller.
    """

    def __init__(self, detector):
        self.seconds: dict[str, float] = {}
        self._wrap(detector.backbone, "forward", "extractor")
        if detector.codec is not None:
            self._wrap(detector.codec, "compress_map", "compress")  # the message's codec calls (kept cells only)
            self._wrap(detector.codec, "restore_map", "restore")

    def _wrap(self, owner, name: str, part: str) -> None:
        inner = getattr(owner, name)

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                self.seconds[part] = self.seconds.get(part, 0.0) + time.perf_counter() - t0

        object.__setattr__(owner, name, timed)  # an instance attribute, as coff.model.export.install does

    def take(self) -> dict[str, float]:
        out, self.seconds = self.seconds, {}
        return out


class QueuedTransport(Liveliness):
    """What the receiver reads from a transport: an inbox queue and which senders are alive."""

    def __init__(self, keys: list[str]):
        super().__init__()
        self.inbox: queue.Queue[Received] = queue.Queue()
        for key in keys:
            self.mark(key, alive=True)


def _load(weights: str, label: str = "torch", grid: str = "weights"):
    """The detector on the backend ``label`` names ("auto", "openvino bf16", ...); ``grid="360"`` widens a
    front-grid set of weights to x in [-70.4, 70.4] m (the anchors follow the grid)."""
    backend, _, precision = label.partition(" ")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        warnings.simplefilter("always", RuntimeWarning)  # a runtime that falls back to torch says so
        detector = load_detector(weights, backend="torch")
        g = detector.cfg.grid
        if grid == "360" and tuple(g.x_range) != tuple(BEVGrid().x_range):
            detector = load_detector(weights, backend="torch", grid=dataclasses.replace(g, x_range=BEVGrid().x_range))
        return accelerate(detector, backend, precision=precision or "fp32")


def _sender_maps(detector, frames) -> list[dict[int, torch.Tensor]]:
    """Every sender's own-frame map, once per frame (the senders' work, not the receiver's)."""
    with torch.inference_mode():
        return [{s.cav_id: _encode(detector, s.points) for s in f.senders} for f in frames]


def run(args, fusion: str, n_senders: int, detectors: dict, frames, maps, out: Path) -> dict[str, dict[str, list]]:
    """Receivers over frames x repeats with ``n_senders`` senders, one per backend (``detectors``: backend ->
    (detector, DenseTimer)), interleaved frame by frame on the same messages; per backend, each frame's stages."""
    scenario, receiver_id = frames[0].scenario, frames[0].receiver.cav_id
    senders = [s.cav_id for s in frames[0].senders[:n_senders]]
    keys = {cav: generate_private_key() for cav in senders}
    trust = TrustStore({c: k.public_key() for c, k in keys.items()})
    nodes = {}
    for backend, (detector, timer) in detectors.items():
        with torch.inference_mode():
            bound = feature_bound(_encode(detector, f.receiver.points) for f in frames[:2])  # as the node calibrates
        checker = MessageChecker(trust, ReceiverSpec.of_detector(detector), CheckConfig(value_bound=bound))
        transport = QueuedTransport([data_key(scenario, c) for c in senders])
        inbox = FrameInbox(transport, checker, data_key(scenario, receiver_id))
        (out / backend / "predictions").mkdir(parents=True, exist_ok=True)
        cfg = ReceiverConfig(data=args.data, split=args.split, scenario=scenario, cav=receiver_id, trust=".",
                             out=str(out / backend), fusion=fusion, budget_ms=60_000.0,
                             score_threshold=args.score_threshold, defence=DefenceConfig(enabled=args.defence == "on"),
                             parallel_verify=args.verify_in_worker)
        nodes[backend] = SimpleNamespace(detector=detector, timer=timer, checker=checker, transport=transport,
                                         inbox=inbox, cfg=cfg)
    first = next(iter(detectors.values()))[0]  # the messages: the same bytes for every backend
    schedule = [(r, k) for r in range(args.repeats) for k in range(len(frames))]
    rows = {backend: {s: [] for s in COLUMNS + ("sizes",)} for backend in detectors}
    order = list(detectors)
    warmup = [(0, k % len(frames)) for k in range(warm_up_calls(args.precision))]  # untimed
    for index, (_, k) in enumerate(tqdm(warmup + schedule, desc=f"{fusion} {n_senders} sender(s)", leave=False)):
        frame = frames[k]
        stamp = f"{index:06d}"  # one frame name per pass, as a replay's timestamps
        messages = [(data_key(scenario, s.cav_id),
                     encode_message(maps[k][s.cav_id], sender=s.cav_id, seq=index, gen_ns=index * FRAME_PERIOD_NS,
                                    scenario=scenario, frame=stamp, pose=matrix_to_pose(s.pose),
                                    grid=first.cfg.grid, model=first.model_id, encoding=args.encoding,
                                    compression=args.compression, private_key=keys[s.cav_id],
                                    codec=codec_name(first), cells=args.message.cells))
                    for s in frame.senders if s.cav_id in senders]
        dataset = SimpleNamespace(agent=lambda *_: frame.receiver)
        for backend in (order if index % 2 == 0 else order[::-1]):  # alternate who runs first
            node = nodes[backend]
            for key, data in messages:
                node.transport.inbox.put(Received(key, data, 0))
            node.timer.take()
            stats = _receive_frame(node.cfg, node.detector, dataset, Clock("frame"), node.checker, node.inbox, index,
                                   stamp, None)
            dense_s = sum(node.timer.take().values())
            if sorted(stats["senders_used"]) != sorted(senders):
                hint = (" (oversize: a 128-channel map on the 360-degree grid is more elements than "
                        "coff.v2v.message.Limits.max_elements; weights with a wire codec fit)"
                        if "oversize" in stats["rejections"] else "")
                raise RuntimeError(f"{backend}, frame {stamp}: fused {stats['senders_used']}, expected {senders}"
                                   f"{hint}: {stats}")
            if index < len(warmup):
                continue
            lat, got = stats["latency_ms"], rows[backend]
            for stage in STAGES[:-1]:
                value = lat[stage]
                got[stage].append(sum(value.values()) if isinstance(value, dict) else value)
            got["defence"].append(stats["defence"].get("ms", 0.0))
            got["dense"].append(dense_s * 1e3 + lat["rpn_head"])
            got["sizes"].append(list(stats["bytes"].values()))
    for node in nodes.values():
        node.inbox.close()
    return rows


def link_row(rows: dict[str, list], link: LinkModel, budget_ms: float) -> str:
    """Bytes per message, median arrival (ms after capture) of each sender's message, how many are on time."""
    send_s = float(np.median(rows["encode"])) / 1e3
    arrivals = [[a for a in arrival_times(sizes, [send_s] * len(sizes), link)] for sizes in rows["sizes"]]
    arrived = [[a * 1e3 if a is not None else np.inf for a in frame] for frame in arrivals]
    median = np.median(np.asarray(arrived), axis=0)
    on_time = np.mean([sum(a <= budget_ms for a in frame) for frame in arrived])
    return (f"{np.mean([b for sizes in rows['sizes'] for b in sizes]):,.0f} | "
            + ", ".join(f"{m:.0f}" for m in median) + f" | {on_time:.1f} of {len(rows['sizes'][0])}")


def _cell(values: list[float]) -> str:
    return f"{np.median(values):.1f} / {np.percentile(values, 90):.1f}"


def _ratio(torch_ms: list[float], ms: list[float]) -> str:
    """How many times faster than eager torch: torch median / this backend's median."""
    return f"{np.median(torch_ms) / max(np.median(ms), 1e-9):.2f}x"


def grid_name(detector) -> str:
    """The detector's grid in words: 360 degrees or the front crop, its x range and map shape."""
    g = detector.cfg.grid
    kind = "360-degree" if g.x_range[0] < 0 else "front"
    return f"{kind} x [{g.x_range[0]:g}, {g.x_range[1]:g}] m, {g.map_shape[0]}x{g.map_shape[1]}"


def _mark(ok: bool) -> str:
    return "ok" if ok else "**MISSED**"


def target_rows(fusion: str, results: dict[int, dict[str, dict]]) -> list[str]:
    """The issue #27 targets of one fusion, one row per backend (``results``: senders -> backend -> rows)."""
    lines = []
    backends = list(next(iter(results.values())))
    for backend in backends:
        cells = []
        for n, limit in TARGET_OWN_MS.items():
            if n not in results:
                cells.append(f"not run (--senders {n})")
                continue
            median = float(np.median(results[n][backend]["own_work"]))
            cells.append(f"{median:.1f} ms {_mark(median <= limit)}")
        spread = max(float(np.percentile(r[backend]["own_work"], 90) / np.median(r[backend]["own_work"]))
                     for r in results.values())
        cells.append(f"{spread:.2f} {_mark(spread <= TARGET_P90)}")
        if backend == "torch":
            cells.append("1.00x (the reference)")
        elif "torch" in backends:
            worst = min(float(np.median(r["torch"]["dense"]) / max(np.median(r[backend]["dense"]), 1e-9))
                        for r in results.values())
            cells.append(f"{worst:.2f}x {_mark(worst >= TARGET_DENSE_X)}")
        else:
            cells.append("no torch in this run (--backend compare)")
        lines.append(f"| {fusion} | {backend} | " + " | ".join(cells) + " |")
    return lines


def _commit() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True)
        return head.stdout.strip() + (" + uncommitted changes" if dirty.stdout.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    """--backend and --grid, shared with bench/sender.py."""
    parser.add_argument("--backend", choices=BENCH_BACKENDS, default="compare",
                        help="the detector's dense parts on this backend (coff.model.runtime); compare: eager torch "
                             "and the fastest installed runtime, interleaved in the same run (default)")
    parser.add_argument("--precision", choices=PRECISIONS, default="fp32",
                        help="the runtimes' arithmetic (coff.model.runtime; bf16: OpenVINO in bfloat16); torch is fp32")
    parser.add_argument("--malloc", choices=("tuned", "default"), default="tuned",
                        help="tuned: glibc keeps freed maps for reuse, as every inference command does "
                             "(coff.model.runtime.keep_freed_memory); default: glibc's own settings")
    parser.add_argument("--grid", choices=("weights", "360"), default="weights",
                        help="weights: the grid the weights were trained on; 360: widen a front grid to x in "
                             "[-70.4, 70.4] m (the issue #27 targets are on the 360-degree grid)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="OPV2V-layout root with >= 3 senders per frame")
    parser.add_argument("--split", default="test")
    parser.add_argument("--frames", type=int, default=None, help="only the first N frames")
    parser.add_argument("--repeats", type=int, default=3, help="passes over the frames")
    parser.add_argument("--fusions", nargs="+", default=["fcooper", "coff"])
    parser.add_argument("--senders", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--weights", default=None, help="default: the shipped weights of each fusion (as the node)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--verify-in-worker", action="store_true",
                        help="decode + verify in the inbox's worker beside the own encode "
                             "(ReceiverConfig.parallel_verify)")
    parser.add_argument("--defence", choices=("on", "off"), default="on")
    parser.add_argument("--encoding", default=BROADCAST_ENCODING, help="the sender node's default")
    parser.add_argument("--compression", default=DEFAULT_COMPRESSION)
    parser.add_argument("--select", default=BROADCAST_SELECT, help="the sender node's default; all: every cell")
    parser.add_argument("--score-threshold", type=float, default=0.1)
    parser.add_argument("--link-mbps", type=float, default=27.0, help="the link model of the second table")
    add_backend_arguments(parser)
    args = parser.parse_args()
    args.message = sender_message(args.encoding, args.compression, args.select)
    torch.set_num_threads(args.threads)
    if args.malloc == "tuned":
        keep_freed_memory()
    backends = bench_backends(args.backend, args.precision)
    dataset = OPV2VDataset(args.data, args.split)
    scenario = dataset.scenarios()[0]
    frames = [dataset.frame(scenario, t) for t in dataset.timestamps(scenario)[:args.frames]]
    load = os.getloadavg()
    where = "in a worker beside" if args.verify_in_worker else "after"
    print(f"{len(frames)} frames of {scenario} x {args.repeats}, {len(frames[0].senders)} senders available, "
          f"torch {args.threads} threads, verify {where} the own encode, "
          f"message {args.message.name}, weights {args.weights or 'the node default of each fusion'}, "
          f"defence {args.defence}, backend {args.backend} ({', '.join(backends)}), malloc {args.malloc}, "
          f"commit {_commit()}")
    print(f"load average before: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} CPUs\n")
    print("median / p90 ms per frame; dense parts = extractor + codec restore + RPN+head\n")
    print("| fusion | senders | backend | " + " | ".join(HEADINGS) + " |")
    print("|---|---|---|" + "---|" * len(HEADINGS))
    link, budget_ms, links = LinkModel(rate_mbps=args.link_mbps), ReceiverConfig.budget_ms, []
    results, grids = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for fusion in args.fusions:
            detectors = {}
            for backend in backends:
                detector = _load(args.weights or BROADCAST_WEIGHTS[fusion], backend, args.grid)
                detectors[backend_of(detector)] = (detector, DenseTimer(detector))
            first = next(iter(detectors.values()))[0]
            grids[fusion] = grid_name(first)
            maps = [{cav: compose(first, fmap, args.message) for cav, fmap in agents.items()}  # what is sent
                    for agents in _sender_maps(first, frames)]
            results[fusion] = {}
            for n in args.senders:
                rows = results[fusion][n] = run(args, fusion, n, detectors, frames, maps, Path(tmp))
                for backend, got in rows.items():
                    print(f"| {fusion} | {n} | {backend} | " + " | ".join(_cell(got[s]) for s in COLUMNS) + " |",
                          flush=True)
                    links.append(f"| {fusion} | {n} | {backend} | " + link_row(got, link, budget_ms) + " |")
    print("\ngrid of the weights: " + "; ".join(f"{f}: {g}" for f, g in grids.items()))
    if any(len(by_n[n]) > 1 and "torch" in by_n[n] for by_n in results.values() for n in by_n):
        print("\nHow many times faster than eager torch in the same run (torch median / backend median)\n")
        print("| fusion | senders | backend | " + " | ".join(HEADINGS) + " |")
        print("|---|---|---|" + "---|" * len(HEADINGS))
        for fusion, by_n in results.items():
            for n, rows in by_n.items():
                for backend, got in rows.items():
                    if backend != "torch" and "torch" in rows:
                        print(f"| {fusion} | {n} | {backend} | "
                              + " | ".join(_ratio(rows["torch"][s], got[s]) for s in COLUMNS) + " |")
    print(f"\nOn one {link.rate_mbps:g} Mbit/s channel, sent at capture + own encode; deadline capture + "
          f"{budget_ms:g} ms\n")
    print("| fusion | senders | backend | bytes/message (mean) | arrival ms after capture (median, per sender) | "
          "on time |")
    print("|---|---|---|---|---|---|")
    print("\n".join(links))
    print(f"\nTargets (issue #27; idle machine, 2 threads, 360-degree grid, default message; this run: "
          f"{args.threads} threads, {'; '.join(sorted(set(grids.values())))}, message {args.message.name})\n")
    print(f"| fusion | backend | own work, 1 sender (median <= {TARGET_OWN_MS[1]:g} ms) | own work, 3 senders "
          f"(median <= {TARGET_OWN_MS[3]:g} ms) | own work p90 / median, worst (<= {TARGET_P90:g}) | "
          f"dense parts vs eager torch, worst (>= {TARGET_DENSE_X:g}x) |")
    print("|---|---|---|---|---|---|")
    for fusion, by_n in results.items():
        print("\n".join(target_rows(fusion, by_n)))
    load = os.getloadavg()
    print(f"\nload average after: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")


if __name__ == "__main__":
    main()
