"""Vehicle processes: a sender replays one agent's frames and publishes signed feature maps; a
receiver computes its own map, waits up to a latency budget for the frame's sender maps, fuses
the ones that passed the checks (or a sender's newest earlier map) and detects.  Both replay at
``rate`` on the wall clock; a receiver that falls behind skips frames as a LiDAR driver would.
Each frame's accounting goes to ``stats.jsonl``.

Clocks: ``wall`` stamps messages with ``time.time_ns()`` (one machine shares it);
``frame`` stamps them with the frame's place in the replay (index x 100 ms), so the freshness
check is deterministic however slow the CPU is (lock-step runs and tests); the receiver's replay is
then not paced (:class:`~coff.v2v.replay.ReplayPacer`; the replay and its clocks are in coff.v2v.replay).
"""
from __future__ import annotations

import json
import logging
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from coff.data.errors import DataError
from coff.data.types import AgentObservation, Detections
from coff.fusion.config import FusionConfig
from coff.fusion.defence import MAX_DENSE_SHARE, DefenceConfig, dense_share, filter_detections, flag_refuted
from coff.fusion.pipeline import build_fusion, decode_heads, receiver_grid_views
from coff.geometry.transforms import matrix_to_pose, pose_to_matrix, sender_to_receiver
from coff.model.detector import load_detector
from coff.model.export import INT8_CALIBRATION_INPUTS
from coff.model.runtime import precision_of
from coff.v2v.checks import Accepted, CheckConfig, MessageChecker, ReceiverSpec, feature_bound
from coff.v2v.keys import TrustStore, load_private_key
from coff.v2v.message import DEFAULT_COMPRESSION, encode_message
from coff.v2v.inbox import FrameInbox, FrameMessages, _sender_id, _sender_order  # noqa: F401 (FrameInbox: nodes API)
from coff.v2v.link import LinkModel
from coff.v2v.share import (BROADCAST_ENCODING, BROADCAST_SELECT, BROADCAST_WEIGHTS, MessageConfig, codec_name,
                            compose, sender_message)
from coff.v2v.replay import (FRAME_PERIOD_NS, Clock, Prefetched, ReplayPacer, _listing, _ms,  # noqa: F401 (nodes API)
                             open_dataset)
from coff.v2v.transport import DEFAULT_KEY_TEMPLATE, Received, Transport, check_endpoints, data_key

log = logging.getLogger("coff.v2v.nodes")

FUSIONS = ("ego", "fcooper", "coff", "attfuse")  # map-level strategies (coff.fusion.pipeline.MAP_METHODS)


def _load_key(path: str):
    """``--key``: this vehicle's private key; a DataError naming the flag when it is not one."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "--key", "is a folder, expected a private key file (<id>.key from coff keys gen)"
                        if path.exists() else "no such file (expected <id>.key from coff keys gen)")
    try:
        head = path.read_bytes()[:4096]
    except OSError as err:
        raise DataError(path, "--key", f"cannot be read ({err.strerror})") from None
    if b"PUBLIC KEY-----" in head:
        raise DataError(path, "--key", "is a public key; expected the private <id>.key (coff keys gen writes the "
                        "public one to trust/<id>.pem for receivers)")
    try:
        return load_private_key(path)
    except DataError:
        raise DataError(path, "--key", "not an unencrypted ECDSA P-256 private key PEM "
                        "(expected <id>.key from coff keys gen)") from None


def _load_trust(path: str) -> TrustStore:
    """``--trust``: a folder holding at least one ``<sender_id>.pem``."""
    path = Path(path)
    if not path.is_dir():
        raise DataError(path, "--trust", "is a file, expected a folder of <sender_id>.pem" if path.exists()
                        else "no such folder (expected the trust/ folder written by coff keys gen)")
    if not any(path.glob("*.pem")):
        others = sorted(p.name for p in path.iterdir())
        raise DataError(path, "--trust", f"holds no .pem public key (expected <sender_id>.pem from coff keys gen; "
                        f"found: {_listing(others)})")
    return TrustStore.from_dir(path)


@torch.no_grad()
def _encode(detector, points: np.ndarray) -> torch.Tensor:
    return detector.encode(torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)).to(detector.device))


# --------------------------------------------------------------------------------------- sender

@dataclass
class SenderConfig:
    """One vehicle replaying its frames onto the network."""

    data: str
    split: str
    scenario: str
    cav: int
    key: str  # private key PEM
    rate: float = 10.0
    encoding: str = BROADCAST_ENCODING
    compression: str = DEFAULT_COMPRESSION
    select: str = BROADCAST_SELECT  # "SCORE[:MARGIN]": spatial selection (coff.v2v.share); "all": none
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    frames: int | None = None
    clock: str = "wall"
    weights: str = BROADCAST_WEIGHTS["coff"]  # sender-frame maps through the codec: align "features", codec trained
    device: str = "cpu"
    key_template: str = DEFAULT_KEY_TEMPLATE
    wait_subscriber_s: float = 30.0  # replay starts once a receiver listens (or after this)
    linger_s: float = 1.0  # keep the session open so the last message is delivered
    allow_remote: bool = False

    def __post_init__(self):
        if not self.rate > 0:
            raise ValueError(f"--rate {self.rate}: expected a replay rate > 0 Hz")
        Clock(self.clock)
        self.message  # a bad --select fails here, before anything loads

    @property
    def message(self) -> MessageConfig:
        try:
            return sender_message(self.encoding, self.compression, self.select)
        except ValueError as err:
            raise ValueError(f"--select {self.select}: {err}") from None


def calibrate_int8(detector, dataset, scenario: str, cav: int, stamps: list[str], work: Callable) -> None:
    """``--precision int8``: a graph calibrates on its first inputs (coff.model.export.INT8_CALIBRATION_INPUTS).
    Hand it this node's own first frames, each encoded and given to ``work`` (the node's dense work on its
    own map), before the 10 Hz replay starts: the quantisation (about a second a part) then costs no frame,
    and a later run on the same frames loads the cached graphs."""
    if precision_of(detector) != "int8":
        return
    with torch.inference_mode():
        for stamp in stamps[:INT8_CALIBRATION_INPUTS]:
            work(_encode(detector, dataset.agent(scenario, cav, stamp).points))


def run_sender(cfg: SenderConfig) -> int:
    """Replay, encode, sign and publish one agent's frames at ``cfg.rate``; returns frames sent."""
    # every input is checked before the (slow) detector load and before any Zenoh session opens
    dataset, stamps = open_dataset(cfg.data, cfg.split, cfg.scenario, cfg.cav, cfg.frames)
    private_key = _load_key(cfg.key)
    check_endpoints(cfg.listen, cfg.allow_remote, "--listen")
    check_endpoints(cfg.connect, cfg.allow_remote, "--connect")
    clock = Clock(cfg.clock)
    detector = load_detector(cfg.weights, cfg.device)
    message = cfg.message
    calibrate_int8(detector, dataset, cfg.scenario, cfg.cav, stamps, lambda fmap: compose(detector, fmap, message))
    key = data_key(cfg.scenario, cfg.cav, cfg.key_template)
    with Transport(cfg.listen, cfg.connect, cfg.allow_remote) as transport:
        publisher = transport.publisher(key)
        transport.announce(key)
        if not transport.wait_for_subscriber(publisher, cfg.wait_subscriber_s):
            log.warning("no subscriber on %s after %.0f s; publishing anyway", key, cfg.wait_subscriber_s)
        period = 1.0 / cfg.rate
        start = time.monotonic()
        replay = Prefetched(dataset, cfg.scenario, cfg.cav, stamps)
        for seq, stamp in enumerate(tqdm(stamps, desc=f"sender {cfg.cav}", unit="frame")):
            agent = replay.agent(cfg.scenario, cfg.cav, stamp)
            gen_ns = clock.now(seq)  # capture: the points are available now
            t0 = time.perf_counter()
            fmap = _encode(detector, agent.points)  # (C, H, W)
            payload = compose(detector, fmap, message)  # the selected cells, through the codec if any
            data = encode_message(payload, sender=cfg.cav, seq=seq, gen_ns=gen_ns, scenario=cfg.scenario,
                                  frame=stamp, pose=matrix_to_pose(agent.pose), grid=detector.cfg.grid,
                                  model=detector.model_id, encoding=cfg.encoding, compression=cfg.compression,
                                  codec=codec_name(detector), cells=message.cells, private_key=private_key, encode_us=int((time.perf_counter() - t0) * 1e6))
            publisher.put(data)
            replay.read_ahead(stamp)  # the next cloud is read while this sender waits for its next frame
            log.info("published frame %s seq %d: %d bytes", stamp, seq, len(data))
            print(f"published {stamp} {len(data)}", flush=True)  # tests and scripts follow progress on stdout
            behind = time.monotonic() - (start + (seq + 1) * period)
            if behind < 0:
                time.sleep(-behind)
            elif behind > period:
                log.warning("sender %d is %.0f ms behind its %g Hz schedule", cfg.cav, behind * 1e3, cfg.rate)
        replay.close()
        time.sleep(cfg.linger_s)
    return len(stamps)


# ------------------------------------------------------------------------------------- receiver

@dataclass
class ReceiverConfig:
    """One vehicle fusing what arrives; checks and fusion constants nest as their own configs."""

    data: str
    split: str
    scenario: str
    cav: int
    trust: str  # directory of <sender_id>.pem
    out: str
    fusion: str = "coff"
    # the late rule's deadline after capture; the rest of the 100 ms frame is for the receiver's own
    # verify + warp + fusion + RPN + NMS (docs/v2v.md, bench/receiver.py)
    budget_ms: float = 60.0
    rate: float = 10.0  # replay rate on the wall clock, Hz (0: back to back); --clock frame is never paced
    reuse_ms: float = 200.0  # oldest earlier map that stands in for a sender with none on time (0: off)
    listen: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: list[str] = field(default_factory=list)
    frames: int | None = None
    clock: str = "wall"
    weights: str = BROADCAST_WEIGHTS["coff"]  # sender-frame maps through the codec: align "features", codec trained
    device: str = "cpu"
    score_threshold: float = 0.1
    key_template: str = DEFAULT_KEY_TEMPLATE
    wait_senders: int = 0  # lock-step start: wait until this many senders are alive
    wait_senders_s: float = 60.0
    calib_frames: int = 2  # own frames used to derive the value bound when checks.value_bound is None
    checks: CheckConfig = field(default_factory=CheckConfig)
    fusion_cfg: FusionConfig = field(default_factory=FusionConfig)
    allow_remote: bool = False
    overwrite: bool = False  # replace the stats and predictions of an earlier run in ``out``
    defence: DefenceConfig = field(default_factory=DefenceConfig)  # plausibility of what signed senders say
    link: LinkModel | None = None  # a modelled channel between the senders and this receiver (coff.v2v.link)
    # decode + verify in the inbox's worker while the own cloud is encoded: off, because on 2 cores the
    # worker slowed the encode more than it hid (docs/benchmarks.md); for a machine with a spare core
    parallel_verify: bool = False

    def __post_init__(self):
        if self.fusion not in FUSIONS:
            raise ValueError(f"fusion must be one of {FUSIONS}, got {self.fusion!r}")
        if not 0 <= self.budget_ms < float("inf"):
            raise ValueError(f"--budget-ms {self.budget_ms}: expected a finite deadline >= 0 ms after capture")
        if not 0 <= self.rate < float("inf"):
            raise ValueError(f"--rate {self.rate}: expected a finite replay rate >= 0 Hz (0: back to back)")
        if not 0 <= self.reuse_ms < float("inf"):
            raise ValueError(f"--reuse-ms {self.reuse_ms}: expected a finite age >= 0 ms (0: no reuse)")
        Clock(self.clock)


def run_receiver(cfg: ReceiverConfig) -> int:
    """Process ``cfg.frames`` frames; writes predictions/<timestamp>.json and stats.jsonl."""
    # every input is checked before the (slow) detector load and before any Zenoh session opens
    dataset, stamps = open_dataset(cfg.data, cfg.split, cfg.scenario, cfg.cav, cfg.frames)
    trust = _load_trust(cfg.trust)
    out = Path(cfg.out)
    above = next((p for p in (out / "predictions", out, *out.parents) if p.exists()), None)
    if above is not None and not above.is_dir():
        raise DataError(above, "--out", "is a file, expected a folder")
    if (out / "stats.jsonl").exists() and not cfg.overwrite:
        raise DataError(out / "stats.jsonl", "--out", "an earlier receiver run is there; pass --overwrite to "
                                                      "replace it, or choose another --out")
    check_endpoints(cfg.listen, cfg.allow_remote, "--listen")
    check_endpoints(cfg.connect, cfg.allow_remote, "--connect")
    clock = Clock(cfg.clock)
    detector = load_detector(cfg.weights, cfg.device)
    calibrate_int8(detector, dataset, cfg.scenario, cfg.cav, stamps,
                   lambda own: detector.head(_as_if_fused(cfg, detector, own)[None]))
    _load_compiled(cfg, detector, dataset.agent(cfg.scenario, cfg.cav, stamps[0]).points)
    (out / "predictions").mkdir(parents=True, exist_ok=True)
    own_key = data_key(cfg.scenario, cfg.cav, cfg.key_template)
    all_keys = data_key(cfg.scenario, "*", cfg.key_template)
    known = [data_key(cfg.scenario, c, cfg.key_template) for c in dataset.cav_ids(cfg.scenario)]
    with Transport(cfg.listen, cfg.connect, cfg.allow_remote, link=cfg.link) as transport, \
            open(out / "stats.jsonl", "w") as stats_file:
        # calibrate before subscribing: senders start replaying once a subscriber is there, and a paced
        # receiver that joined late would start its own replay frames behind theirs
        own_maps, checker = _make_checker(cfg, detector, dataset, stamps, trust)
        transport.subscribe(all_keys)
        transport.watch_liveliness(all_keys)
        _wait_for_senders(transport, own_key, cfg.wait_senders, cfg.wait_senders_s)
        inbox = FrameInbox(transport, checker, own_key, known, reuse_ms=_reuse_ms(cfg))
        replay = Prefetched(dataset, cfg.scenario, cfg.cav, stamps)
        pacer = ReplayPacer(cfg.rate if clock.mode == "wall" else 0.0, len(stamps))
        try:
            for index, stamp in enumerate(tqdm(stamps, desc=f"receiver {cfg.cav}", unit="frame")):
                own_map = own_maps.pop(stamp, None)
                if pacer.skips(index):
                    stats = _skip_frame(replay, inbox, pacer, index, stamp)
                else:
                    stats = _receive_frame(cfg, detector, replay, clock, checker, inbox, index, stamp, own_map,
                                           capture_ns=pacer.capture_ns(index))
                    replay.read_ahead(stamp)  # read while the pacer waits for the next capture
                stats_file.write(json.dumps(stats) + "\n")
                stats_file.flush()
        finally:
            inbox.close()
            replay.close()
    log.info("rejections over the run: %s", dict(checker.rejections))
    return len(stamps)


def _reuse_ms(cfg: ReceiverConfig) -> float:
    """The inbox's reuse age: none for ego (it fuses nothing); never past the freshness window, so a
    held message reused is never refused as stale and no map older than the checks allow is fused."""
    return 0.0 if cfg.fusion == "ego" else min(cfg.reuse_ms, cfg.checks.window_ms)


def _load_compiled(cfg: ReceiverConfig, detector, points: np.ndarray) -> None:
    """Run the compiled warp and NMS once before the replay: their first call in a process loads them from
    numba's cache (0.4 s; 1 s the first time on a machine), which would otherwise cost the first fused frame."""
    with torch.inference_mode():
        own = _encode(detector, points)
        if cfg.fusion != "ego":
            receiver_grid_views([own], [np.eye(4)], detector.cfg.grid, cfg.fusion_cfg)
        decode_heads(detector, detector.head(own[None]), cfg.fusion_cfg, cfg.score_threshold)


def _as_if_fused(cfg: ReceiverConfig, detector, own: torch.Tensor) -> torch.Tensor:
    """The own map fused with itself, as if from a sender at the receiver's pose: an input on the scale of the
    fused maps the head reads (CoFF's X and Y scale them), for the int8 calibration before any sender is heard."""
    if cfg.fusion == "ego":
        return own
    everywhere = torch.ones(own.shape[1:], dtype=torch.bool, device=own.device)
    return build_fusion(cfg.fusion, cfg.fusion_cfg, detector).fuse(own, [own], [everywhere])


def _make_checker(cfg: ReceiverConfig, detector, dataset, stamps: list[str],
                  trust: TrustStore) -> tuple[dict, MessageChecker]:
    """The checker; without a configured value bound, derive it from this model's own first frames."""
    own_maps = {}
    if cfg.checks.value_bound is None:
        for stamp in stamps[:cfg.calib_frames]:
            points = dataset.agent(cfg.scenario, cfg.cav, stamp).points
            t0 = time.perf_counter()
            own_maps[stamp] = (_encode(detector, points), time.perf_counter() - t0)  # reused, with its time
        cfg.checks.value_bound = feature_bound(m for m, _ in own_maps.values())
        log.info("value bound from %d own frames: %.4g", len(own_maps), cfg.checks.value_bound)
    checker = MessageChecker(trust, ReceiverSpec.of_detector(detector), cfg.checks)
    return own_maps, checker


def _wait_for_senders(transport: Transport, own_key: str, count: int, timeout_s: float) -> None:
    """Lock-step start: block until ``count`` senders have shown up (a fast one may be done already)."""
    deadline = time.monotonic() + timeout_s
    with transport.alive_changed:
        while len(transport.seen - {own_key}) < count and time.monotonic() < deadline:
            transport.alive_changed.wait(timeout=0.1)
        if len(transport.seen - {own_key}) < count:
            log.warning("only %d of %d senders seen after %.0f s", len(transport.seen - {own_key}), count, timeout_s)


@dataclass
class FusedFrame:
    """The receiver's work after the messages are in: boxes, the senders kept, stage times (s)."""

    detections: Detections
    method: str
    accepted: list[Accepted]
    coverage: list[np.ndarray]  # (H, W) bool per kept sender: its overlap with the receiver grid
    T_s2r: list[np.ndarray]
    seconds: dict[str, float]  # warp, fuse, rpn_head, nms
    implausible: Counter


def _fuse_detect(cfg: ReceiverConfig, detector, own_map: torch.Tensor, accepted: list,
                 receiver_pose: np.ndarray) -> FusedFrame:
    """Warp every sender at once, drop maps too dense to be a LiDAR scan (counted), fuse, RPN + head, NMS."""
    grid, implausible, seconds = detector.cfg.grid, Counter(), {}
    T_s2r = [sender_to_receiver(pose_to_matrix(a.header.pose), receiver_pose) for a in accepted]
    t0 = time.perf_counter()
    warped, masks = own_map.new_zeros((0, *own_map.shape)), torch.zeros((0, *grid.map_shape), dtype=torch.bool)
    if cfg.fusion != "ego" and accepted:
        maps = [torch.from_numpy(a.features).to(own_map.device) for a in accepted]  # K (C, H, W), not copied
        warped, masks = receiver_grid_views(maps, T_s2r, grid, cfg.fusion_cfg)  # one warp call for all senders
        if cfg.defence.enabled:
            keep = [k for k in range(len(accepted)) if dense_share(warped[k], masks[k]) <= MAX_DENSE_SHARE]
            if len(keep) < len(accepted):  # indexing copies the maps: only when one is dropped
                implausible["implausible_dense"] += len(accepted) - len(keep)
                accepted, T_s2r = [accepted[k] for k in keep], [T_s2r[k] for k in keep]
                index = torch.tensor(keep, dtype=torch.long)
                warped, masks = warped[index], masks[index]
    else:
        accepted, T_s2r = [], []  # ego: nothing of theirs is used
    seconds["warp"] = time.perf_counter() - t0
    method = cfg.fusion if accepted else "ego"
    t0 = time.perf_counter()
    fused, _ = build_fusion(method, cfg.fusion_cfg, detector).fuse_with_info(own_map, list(warped),
                                                                      list(masks))  # (C, H, W)
    seconds["fuse"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = detector.head(fused[None])  # the RPN runs here with split "extractor"
    seconds["rpn_head"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    detections = decode_heads(detector, out, cfg.fusion_cfg, cfg.score_threshold)[0]
    seconds["nms"] = time.perf_counter() - t0
    return FusedFrame(detections, method, accepted, list(masks.cpu().numpy()), T_s2r, seconds, implausible)


def _skip_frame(replay: Prefetched, inbox: FrameInbox, pacer: ReplayPacer, index: int, stamp: str) -> dict:
    """Leave frame ``stamp`` out: the next one is captured already, and working on this one would only
    fall further behind."""
    behind_ms = pacer.behind_ms(index)
    replay.skip(stamp)
    inbox.skip(stamp)
    log.warning("frame %s skipped: %.0f ms behind its capture, the next frame is in", stamp, behind_ms)
    return {"frame": stamp, "index": index, "skipped": True, "behind_ms": behind_ms}


def _idle_s(spans: list[tuple[float, float]], start: float, end: float) -> float:
    """Seconds of ``spans`` inside [start, end]: the worker's waits while the receiver had nothing else to do."""
    return sum(max(0.0, min(b, end) - max(a, start)) for a, b in spans)


def _receive_frame(cfg: ReceiverConfig, detector, dataset, clock: Clock, checker: MessageChecker,
                   inbox: FrameInbox, index: int, stamp: str, own_map, capture_ns: int | None = None) -> dict:
    """One frame: own map, the messages collected and checked (beside it with ``parallel_verify``), fuse, detect.

    ``capture_ns``: the frame's capture on the wall clock (paced replay); None: now, as processing starts.
    """
    receiver = dataset.agent(cfg.scenario, cfg.cav, stamp)
    rejected_before = Counter(checker.rejections)
    t_capture = time.perf_counter()  # processing starts: own_work counts from here
    started_ns = time.time_ns()
    capture_ns = started_ns if capture_ns is None else capture_ns
    deadline_ns = capture_ns + int(cfg.budget_ms * 1e6)  # the late rule's deadline: capture + budget
    args = (stamp, deadline_ns, cfg.fusion != "ego", receiver.pose, lambda: clock.now(index))
    pending = inbox.start(*args) if cfg.parallel_verify else None  # decode + verify beside the own encode
    with torch.inference_mode():
        if own_map is None:
            own_map = _encode(detector, receiver.points)  # (C, H, W)
            encode_s, earlier_s = time.perf_counter() - t_capture, 0.0
        else:
            own_map, encode_s = own_map  # computed during calibration, before this frame's capture
            earlier_s = encode_s
        t_wait = time.perf_counter()
        got = pending.result() if pending is not None else inbox.collect(*args)
        t_got = time.perf_counter()
        missing = inbox.missing(got.on_time)
        usable = sorted(got.accepted + got.reused, key=lambda a: a.header.sender)
        accepted = _nearest(usable, receiver, cfg.fusion_cfg.max_senders)
        result = _fuse_detect(cfg, detector, own_map, accepted, receiver.pose)
    t_boxes = time.perf_counter()
    used = {str(a.header.sender) for a in result.accepted}
    reused = {sid: age for sid, age in got.reused_age_ms.items() if sid in used}
    _log_senders(cfg, stamp, result, missing, reused)
    detections, defence = result.detections, {}
    if cfg.defence.enabled and result.method != "ego":
        t4 = time.perf_counter()
        detections, removed = filter_detections(result.detections, receiver.points, cfg.defence)
        flagged = flag_refuted(result.detections, removed, result.coverage, detector.cfg.grid, cfg.defence)
        result.implausible["implausible_boxes"] += sum(flagged)
        defence = {"removed_boxes": int(removed.sum()), "ms": _ms(time.perf_counter() - t4)}
    prediction = {"scenario": cfg.scenario, "timestamp": stamp, "receiver": cfg.cav, "fusion": result.method,
                  "senders": [a.header.sender for a in result.accepted], **detections.to_json()}
    (Path(cfg.out) / "predictions" / f"{stamp}.json").write_text(json.dumps(prediction))
    idle_s = _idle_s(got.idle, t_wait, t_got)
    return {
        "frame": stamp, "index": index, "fusion": result.method,
        "senders_used": [a.header.sender for a in result.accepted], "reused": reused,
        "bytes": _bytes_by_sender(got.on_time), "missing": [_sender_id(k) for k in missing],
        "late": got.late, "lost": got.lost, "link_bytes": got.link_bytes, "late_total": inbox.late,
        "rejections": dict(Counter(checker.rejections) - rejected_before + result.implausible),
        "boxes": len(detections), "defence": defence,
        "behind_ms": _ms(max(0, started_ns - capture_ns) / 1e9),  # processing start - capture
        "latency_ms": _latency_ms(got, result, encode_s, t_got - t_wait - idle_s, idle_s,
                                  t_boxes - t_capture - idle_s + earlier_s),
    }


def _log_senders(cfg: ReceiverConfig, stamp: str, result: FusedFrame, missing: list[str], reused: dict) -> None:
    """Ego-only and a sender with no map at all are warnings; an earlier map standing in is expected (info)."""
    without = [k for k in missing if _sender_id(k) not in reused]
    if cfg.fusion != "ego" and not result.accepted:
        log.warning("frame %s: no sender map usable (missing %s), ego-only", stamp, missing or "none")
    elif without:
        log.warning("frame %s: no map from %s by the %.0f ms deadline", stamp, without, cfg.budget_ms)
    if reused:
        log.info("frame %s: reused earlier maps (sender: age ms) %s", stamp, reused)


def _bytes_by_sender(items: list[Received]) -> dict[str, int]:
    out: dict[str, int] = {}
    for item in items:
        out[_sender_id(item.key)] = out.get(_sender_id(item.key), 0) + len(item.data)
    return out


def _latency_ms(got: FrameMessages, result: FusedFrame, encode_s: float, verify_after_s: float, wait_s: float,
                own_work_s: float) -> dict:
    """The frame's latency breakdown (ms); ``own_work`` is what bench/receiver.py measures.

    ``end_to_end`` waits only for this frame's messages: a reused map arrived earlier, its check (if
    it was held unchecked) is ``reuse_verify``.
    """
    on_time = {str(ok.header.sender) for ok in got.accepted}
    used = {str(a.header.sender) for a in result.accepted} & on_time
    verify_ms = {_sender_id(item.key): _ms(seconds) for item, _, seconds in got.checked}
    sender_encode = {str(ok.header.sender): round(ok.header.encode_us / 1e3, 3) for _, ok, _ in got.checked if ok}
    transport = {str(ok.header.sender): round((item.recv_ns - ok.header.sent_ns) / 1e6, 3)
                 for item, ok, _ in got.checked if ok}
    s = result.seconds
    arrival = max([sender_encode[u] + transport[u] for u in used], default=0.0)
    receive_ms = sum(verify_ms[u] for u in used) + _ms(got.reuse_verify_s)
    return {"encode": _ms(encode_s), "sender_encode": sender_encode, "transport": transport, "decode_verify": verify_ms,
            "verify_after_encode": _ms(max(verify_after_s, 0.0)), "warp": _ms(s["warp"]), "fuse": _ms(s["fuse"]),
            "warp_fuse": _ms(s["warp"] + s["fuse"]), "rpn_head": _ms(s["rpn_head"]), "nms": _ms(s["nms"]),
            "head": _ms(s["rpn_head"] + s["nms"]), "wait": _ms(wait_s), "own_work": _ms(own_work_s),
            "reuse_verify": _ms(got.reuse_verify_s),
            # capture -> boxes without waiting: own encode runs beside the senders', verification after it
            "end_to_end": round(max(_ms(encode_s), arrival) + receive_ms + _ms(s["warp"] + s["fuse"])
                                + _ms(s["rpn_head"] + s["nms"]), 3)}


def _nearest(accepted: list, receiver: AgentObservation, max_senders: int) -> list:
    """Keep the ``max_senders`` nearest senders, in sender-id order (as the offline pipeline does)."""
    if len(accepted) <= max_senders:
        return accepted
    xy = receiver.pose[:2, 3]
    distance = [np.hypot(a.header.pose[0] - xy[0], a.header.pose[1] - xy[1]) for a in accepted]
    keep = sorted(np.argsort(distance, kind="stable")[:max_senders])
    return [accepted[k] for k in keep]
