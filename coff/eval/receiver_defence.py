"""The receiver's defence over one frame, and its bookkeeping in one place.

Three checks, each the rule of :mod:`coff.fusion.defence` (the V2V receiver runs the same):

1. **agreement gate** (:meth:`FrameDefence.gate`), before fusion: a sender whose own boxes, moved
   by the pose it claims, sit off the receiver's where both see the same cars has its pose refitted
   on those cars (``DefenceConfig.correct_pose``); one that still disagrees is dropped for every
   method;
2. **map density check**, inside fusion (:mod:`coff.eval.encoding`): a sender map non-zero in
   implausibly many of its covered cells is left out; armed by :meth:`FrameDefence.prepare`;
3. **free-space box check** (:meth:`FrameDefence.check`), after fusion: boxes the receiver's own
   rays pass through are removed, and the senders whose overlap holds them are flagged.

What the defence did to each variant goes into ``FrameRecord.defence`` as one
:class:`~coff.eval.records.DefenceRecord`, and the boxes before the check into
``FrameRecord.undefended``.  Times are the receiver's own work, in milliseconds.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Sequence

from coff.data.types import CoopFrame, Detections
from coff.eval.encoding import EncodedFrame
from coff.eval.records import DefenceRecord, FrameRecord
from coff.fusion.defence import (Agreement, DefenceConfig, filter_detections, flag_refuted, points_by_azimuth,
                                 sender_agreement)
from coff.fusion.warp import coverage_masks
from coff.geometry.boxes import transform_boxes
from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import invert, sender_to_receiver


def sender_agreements(late: EncodedFrame, senders: Sequence[int], score_threshold: float,
                      correct: bool) -> list[Agreement]:
    """How each sender's own boxes agree with the receiver's where both see the same cars.

    Uses the agents' own-frame detections that late fusion decodes anyway (a sender would send its
    boxes with its map: a few kB), moved by the pose each sender claims.
    """
    own = late.agents_detected(score_threshold)
    return [sender_agreement(own[0].boxes, own[0].scores, transform_boxes(own[1 + k].boxes, late.transforms[k]),
                             own[1 + k].scores, correct) for k in range(len(senders))]


def corrected_frame(frame: CoopFrame, senders: Sequence[int], agreements: Sequence[Agreement]) -> CoopFrame:
    """``frame`` with each corrected sender's claimed pose replaced by its refit (the truth is kept)."""
    agents = list(frame.agents)
    P_r = frame.receiver.pose
    for i, agreement in zip(senders, agreements):
        if agreement.correction is not None:  # P_s' = P_r C P_r^-1 P_s: C acts in the receiver frame
            agents[i] = dataclasses.replace(agents[i], pose=P_r @ agreement.correction @ invert(P_r) @ agents[i].pose)
    return dataclasses.replace(frame, agents=agents)


class FrameDefence:
    """The defence's state over one frame: what the gate dropped, the receiver's rays, the senders' overlaps."""

    def __init__(self, config: DefenceConfig):
        self.config = config
        self.gated = 0  # senders the agreement gate dropped
        self.corrected = 0  # senders whose claimed pose it refitted (and kept)
        self.setup_ms = 0.0  # the gate, then the rays and overlaps: once per frame, charged to every variant
        self.rays = None
        self.coverage: list = []
        self.grid: BEVGrid | None = None

    @classmethod
    def for_frame(cls, config: DefenceConfig | None, senders: Sequence[int]) -> "FrameDefence | None":
        """The frame's defence, or None when it is off or there is no sender to check."""
        return cls(config) if config is not None and config.enabled and senders else None

    def gate(self, late: EncodedFrame, frame: CoopFrame, senders: Sequence[int],
             score_threshold: float) -> tuple[CoopFrame, list[int]]:
        """The agreement gate: the frame with the corrected poses, and the senders kept (in order)."""
        late.agents_detected(score_threshold)  # decoded for late fusion anyway: the senders' boxes
        start = time.perf_counter()
        agreements = sender_agreements(late, senders, score_threshold, self.config.correct_pose)
        kept = [(i, a) for i, a in zip(senders, agreements) if not a.disagrees]
        frame = corrected_frame(frame, [i for i, _ in kept], [a for _, a in kept])
        self.setup_ms = 1e3 * (time.perf_counter() - start)
        self.gated = len(senders) - len(kept)
        self.corrected = sum(a.correction is not None for _, a in kept)
        return frame, [i for i, _ in kept]

    def prepare(self, frame: CoopFrame, senders: Sequence[int], grid: BEVGrid, encodings: Sequence) -> None:
        """Once per frame: the receiver's rays and the kept senders' overlaps; arms the map density check."""
        start = time.perf_counter()
        self.rays = points_by_azimuth(frame.receiver.points)
        transforms = [sender_to_receiver(frame.agents[i].pose, frame.receiver.pose) for i in senders]
        self.coverage, self.grid = list(coverage_masks(transforms, grid)), grid
        self.setup_ms += 1e3 * (time.perf_counter() - start)
        for e in encodings:
            if e is not None:
                e.check_density = True

    @property
    def armed(self) -> bool:
        return self.rays is not None

    def check(self, record: FrameRecord, name: str, detections: Detections, encoded: EncodedFrame | None) -> Detections:
        """The boxes of variant ``name`` that the receiver's rays do not refute; its DefenceRecord into ``record``."""
        start = time.perf_counter()
        kept, removed = filter_detections(detections, self.rays, self.config)
        flagged = flag_refuted(detections, removed, self.coverage, self.grid, self.config)
        ms = 1e3 * (time.perf_counter() - start)
        dense = len(encoded.dense_senders) if encoded is not None else 0
        senders = len(self.coverage) + self.gated
        record.undefended[name] = detections
        record.defence[name] = DefenceRecord(removed=int(removed.sum()),
                                             flagged=min(senders, int(sum(flagged)) + dense + self.gated),
                                             senders=senders, ms=ms + self.setup_ms, dense=dense, gated=self.gated,
                                             corrected=self.corrected)
        return kept

    def all_gated(self, record: FrameRecord) -> None:
        """Every sender gated: the methods ran as ego; each cooperative variant's record says why."""
        for name in record.detections:
            if name != "ego":
                record.defence[name] = DefenceRecord(flagged=self.gated, senders=self.gated, ms=self.setup_ms,
                                                     gated=self.gated)
