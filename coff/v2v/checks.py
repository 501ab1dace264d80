"""Receiver-side checks on every V2V message before its map may be fused.

In the spirit of ETSI TS 102 723-8 / IEEE 1609.2 receivers: authenticity (trust store +
signature), freshness (generation time inside [now - window, now + future]), no replay,
plausibility (pose within radio range, same grid/shape/model) and sane values (finite, within
a bound from the model's own activation statistics: CoFF up-weights sender maps, so one
sender with huge values would win every max).  Every rejection is counted and logged.
"""
from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np

from coff.geometry.grid import BEVGrid
from coff.v2v.keys import TrustStore
from coff.v2v.message import (Limits, MessageHeader, Rejected, RejectReason, decode_payload,
                              parse_envelope)

log = logging.getLogger("coff.v2v.checks")

DEFAULT_BOUND_K = 4.0
DEFAULT_BOUND_QUANTILE = 99.99


@dataclass
class CheckConfig:
    """Receiver acceptance policy (YAML-loadable); times in ms, distances in m."""

    window_ms: float = 200.0  # oldest accepted generation time, behind now
    future_ms: float = 40.0  # newest accepted generation time, ahead of now (clock skew)
    max_range_m: float = 70.0  # communication range: farther senders are implausible
    max_tilt_deg: float = 45.0  # |roll| and |pitch| of a road vehicle's LiDAR
    value_bound: float | None = None  # None: only finiteness and sign are checked
    nonnegative: bool = True  # the encoder ends in a ReLU, so honest maps are >= 0
    max_message_bytes: int = Limits.max_message_bytes
    max_decompressed_bytes: int = Limits.max_decompressed_bytes
    limits: Limits = field(init=False)

    def __post_init__(self):
        if self.window_ms <= 0 or self.future_ms < 0 or self.max_range_m <= 0:
            raise ValueError("CheckConfig: window_ms and max_range_m must be > 0, future_ms >= 0")
        self.limits = Limits(max_message_bytes=self.max_message_bytes,
                             max_decompressed_bytes=self.max_decompressed_bytes)


@dataclass(frozen=True)
class ReceiverSpec:
    """What the receiver's own model sends and reads; a sender message must match it exactly.

    ``shape`` is the payload's (c, H, W): the full map's channels, or the codec's ``wire_channels``.
    ``restore`` turns a decoded payload back into the (C, H, W) map (None: the payload is the map).
    """

    grid: BEVGrid
    model_id: str
    shape: tuple[int, int, int]  # (c, H, W) on the wire
    codec: str = ""  # "" or "c<wire_channels>" (coff.v2v.share.codec_name)
    restore: Callable[[MessageHeader, np.ndarray], np.ndarray] | None = field(default=None, compare=False)

    @classmethod
    def of_detector(cls, detector) -> "ReceiverSpec":
        """Spec from a CooperativeDetector (its grid, model id, wire shape and codec)."""
        from coff.v2v.share import codec_name, restore, wire_shape

        return cls(grid=detector.cfg.grid, model_id=str(detector.model_id), shape=wire_shape(detector),
                   codec=codec_name(detector), restore=lambda header, payload: restore(detector, header, payload))


@dataclass
class Accepted:
    """A message that passed every check, with its decoded (C, H, W) float32 map."""

    header: MessageHeader
    features: np.ndarray
    size: int  # bytes on the wire


def feature_bound(maps: Iterable, k: float = DEFAULT_BOUND_K, quantile: float = DEFAULT_BOUND_QUANTILE) -> float:
    """Value bound = k x the given percentile of the non-zero feature values of ``maps``.

    Background cells are exactly zero and would drag the percentile down, so only
    non-zero values count.  Calibrate on the receiver's own frames (its model is the one
    that must have produced the sender's map, see ReceiverSpec).
    """
    values = []
    for fmap in maps:
        arr = fmap.detach().cpu().numpy() if hasattr(fmap, "detach") else np.asarray(fmap)
        values.append(np.abs(arr[arr != 0]).astype(np.float32))
    flat = np.concatenate(values) if values else np.zeros(0, np.float32)
    if flat.size == 0:
        raise ValueError("feature_bound: the calibration maps are all zero")
    return float(k * np.percentile(flat, quantile))


class MessageChecker:
    """Parses, authenticates and vets incoming messages; counts every rejection by reason."""

    def __init__(self, trust: TrustStore, spec: ReceiverSpec, cfg: CheckConfig | None = None):
        self.trust, self.spec = trust, spec
        self.cfg = cfg or CheckConfig()
        self.rejections: Counter[str] = Counter()
        self._seen: dict[tuple[int, int], int] = {}  # (sender, seq) -> gen_ns, inside the window
        self._grid = spec.grid.to_dict()

    def check(self, data: bytes, now_ns: int, receiver_pose: np.ndarray) -> Accepted:
        """Accept ``data`` or raise Rejected (after counting and logging the reason)."""
        try:
            return self._check(data, now_ns, receiver_pose)
        except Rejected as rej:
            self._count(rej, data)
            raise
        except Exception as err:  # a decoder bug must not take the receiver down
            rej = Rejected(RejectReason.MALFORMED, f"unexpected {type(err).__name__}: {err}")
            self._count(rej, data)
            raise rej from None

    def accept(self, data: bytes, now_ns: int, receiver_pose: np.ndarray) -> Accepted | None:
        """Like :meth:`check`, but returns None for a rejected message (already counted)."""
        try:
            return self.check(data, now_ns, receiver_pose)
        except Rejected:
            return None

    def _count(self, rej: Rejected, data) -> None:
        self.rejections[rej.reason.value] += 1
        log.warning("rejected %d-byte message: %s", len(data) if hasattr(data, "__len__") else -1, rej)

    def _check(self, data: bytes, now_ns: int, receiver_pose: np.ndarray) -> Accepted:
        cfg = self.cfg
        envelope = parse_envelope(data, cfg.limits)
        h = envelope.header
        key = self.trust.get(h.sender)
        if key is None:
            raise Rejected(RejectReason.UNKNOWN_SENDER, f"sender {h.sender} is not in the trust store")
        envelope.verify(key)  # before anything costly: an unauthenticated payload is never inflated
        age_ms = (now_ns - h.gen_ns) / 1e6
        if age_ms > cfg.window_ms:
            raise Rejected(RejectReason.STALE, f"sender {h.sender} seq {h.seq}: {age_ms:.1f} ms old")
        if -age_ms > cfg.future_ms:
            raise Rejected(RejectReason.FUTURE, f"sender {h.sender} seq {h.seq}: {-age_ms:.1f} ms ahead")
        self._remember(h, now_ns)
        self._check_pose(h, receiver_pose)
        if h.grid != self._grid:
            raise Rejected(RejectReason.GRID_MISMATCH, f"sender {h.sender} grid {h.grid} != {self._grid}")
        if tuple(h.shape) != tuple(self.spec.shape):
            raise Rejected(RejectReason.SHAPE_MISMATCH, f"sender {h.sender} shape {h.shape} != {self.spec.shape}")
        if h.model != self.spec.model_id:
            raise Rejected(RejectReason.MODEL_MISMATCH, f"sender {h.sender} model {h.model!r} != {self.spec.model_id!r}")
        if h.codec != self.spec.codec:
            raise Rejected(RejectReason.CODEC_MISMATCH, f"sender {h.sender} codec {h.codec!r} != {self.spec.codec!r}")
        payload = decode_payload(envelope, cfg.limits)
        if not np.isfinite(payload).all():  # before the codec: a NaN code would spread over a cell's channels
            raise Rejected(RejectReason.NON_FINITE, f"sender {h.sender} payload has NaN/inf")
        features = payload if self.spec.restore is None else self.spec.restore(h, payload)
        self._check_values(h, features)  # on the map that will be fused, whatever the codec
        return Accepted(header=h, features=features, size=envelope.size)

    def _remember(self, h: MessageHeader, now_ns: int) -> None:
        """Replay = a (sender, seq) already seen inside the freshness window."""
        horizon = now_ns - int((self.cfg.window_ms + self.cfg.future_ms) * 1e6)
        if len(self._seen) > 256:
            self._seen = {k: t for k, t in self._seen.items() if t >= horizon}
        ident = (h.sender, h.seq)
        if ident in self._seen and self._seen[ident] >= horizon:
            raise Rejected(RejectReason.REPLAY, f"sender {h.sender} seq {h.seq} already received")
        self._seen[ident] = h.gen_ns

    def _check_pose(self, h: MessageHeader, receiver_pose: np.ndarray) -> None:
        x, y, z, roll, _yaw, pitch = h.pose
        distance = float(np.hypot(x - receiver_pose[0, 3], y - receiver_pose[1, 3]))
        if distance > self.cfg.max_range_m:
            raise Rejected(RejectReason.IMPLAUSIBLE_POSE, f"sender {h.sender} is {distance:.1f} m away")
        if abs(roll) > self.cfg.max_tilt_deg or abs(pitch) > self.cfg.max_tilt_deg:
            raise Rejected(RejectReason.IMPLAUSIBLE_POSE, f"sender {h.sender} tilted roll={roll} pitch={pitch}")

    def _check_values(self, h: MessageHeader, features: np.ndarray) -> None:
        # min and max carry a NaN through and show an inf: two passes over the map, not four and a copy
        low, high = float(features.min(initial=0.0)), float(features.max(initial=0.0))
        if not (np.isfinite(low) and np.isfinite(high)):
            raise Rejected(RejectReason.NON_FINITE, f"sender {h.sender} map has NaN/inf")
        if self.cfg.nonnegative and low < 0:
            raise Rejected(RejectReason.OUT_OF_BOUNDS, f"sender {h.sender} map has negative values")
        bound = self.cfg.value_bound
        peak = max(-low, high)
        if bound is not None and peak > bound:
            raise Rejected(RejectReason.OUT_OF_BOUNDS, f"sender {h.sender} max |value| {peak:.3g} > bound {bound:.3g}")
