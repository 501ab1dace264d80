"""What the receiver gets: the frames through the channel, the senders it uses, a sender's PGD attack.

The channel's effects (pose error, delay, loss, spoofed or erased points) act on the frames
before anything is encoded (:func:`received_frames`, :mod:`coff.channel.perturb`); a PGD attack
acts on a sender's map inside fusion, so it is armed here (:func:`arm_attack`) and applied by the
fusion step (:func:`attacked_maps`).  With a link model (``EvalConfig.link_mbps``), the senders'
real messages share one channel and only those that arrive by the frame's deadline are fused
(:func:`deliver_on_link`).  The ground truth is never perturbed.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import torch

from coff.channel.perturb import Perturbation, attacker_index, count_frames, perturbed_frames
from coff.channel.pgd import pgd_sender_map
from coff.data.types import CoopFrame
from coff.fusion.config import FusionConfig
from coff.fusion.pipeline import select_senders


def received_frames(dataset, perturbation: Perturbation, skip_first: int = 0,
                    max_frames: int | None = None) -> tuple[Iterator[CoopFrame], int]:
    """The frames as the receiver gets them under ``perturbation``, and how many there will be.

    ``skip_first`` leaves out each scenario's first frames (those without the history a delay needs).
    """
    available = count_frames(dataset, skip_first)
    n = available if max_frames is None else min(max_frames, available)
    if n == 0:
        raise FileNotFoundError(f"no frames in {Path(dataset.split_dir)} with {skip_first} earlier frames")
    return itertools.islice(perturbed_frames(dataset, perturbation, skip_first), n), n


def selected_senders(frame: CoopFrame, fusion_cfg: FusionConfig) -> list[int]:
    """Indices into ``frame.agents`` of the senders the pipeline uses (its rule), in frame order."""
    chosen = {id(a) for a in select_senders(frame, fusion_cfg)}
    return [i for i, a in enumerate(frame.agents) if i > 0 and id(a) in chosen]


def nearest_subset(frame: CoopFrame, senders: Sequence[int], n: int) -> list[int]:
    """Positions (into ``senders``) of the ``n`` nearest senders, in frame order."""
    receiver_xy = frame.receiver.pose[:2, 3]
    dist = [float(np.hypot(*(frame.agents[i].pose[:2, 3] - receiver_xy))) for i in senders]
    return sorted(np.argsort(dist, kind="stable")[:n].tolist())


@dataclass
class MapAttack:
    """PGD by the sender at position ``sender`` of the frame's selected senders (coff.channel.pgd)."""

    sender: int
    gt_boxes: np.ndarray  # (M, 7) receiver frame: the white-box attacker knows where the cars are
    eps: float
    steps: int


def arm_attack(encodings: Sequence, frame: CoopFrame, senders: Sequence[int],
               perturbation: Perturbation | None) -> None:
    """Give every encoding (``.attack``) the PGD attack of the frame's malicious sender (the nearest one)."""
    if perturbation is None or perturbation.attack != "pgd":
        return
    a = attacker_index(frame)
    if a is None or 1 + a not in senders:
        return
    attack = MapAttack(senders.index(1 + a), frame.gt_in_receiver_frame(), perturbation.pgd_eps, perturbation.pgd_steps)
    for e in encodings:
        if e is not None:
            e.attack = attack


def attacked_maps(attack: MapAttack | None, detector, strategy, receiver_map: torch.Tensor, maps: list,
                 cells: list, used: Sequence[int]) -> list:
    """The sender maps fusion gets: the attacker's replaced by its PGD map when it is among ``used``."""
    if attack is None or attack.sender not in used:
        return maps
    at = used.index(attack.sender)
    with torch.enable_grad():
        maps[at] = pgd_sender_map(detector, strategy, receiver_map, maps, cells, at, attack.gt_boxes,
                                  attack.eps, attack.steps)
    return maps


def deliver_on_link(encodings: Sequence, frame: CoopFrame, cfg) -> dict[str, int]:
    """Which senders' messages make the frame's deadline on the modelled link, for every map detector.

    Every sender sends at capture (t = 0) on one shared channel (:func:`coff.v2v.link.arrival_times`):
    a message arriving later than ``cfg.link_budget_ms`` is late, a lost one never arrives; the fusion
    then leaves both out (``EncodedFrame.delivered``).  Each detector's messages get a channel of their
    own, as if every vehicle ran that method.  Returns the frame's counts: messages, late, lost.
    """
    import zlib

    from coff.v2v.link import LinkModel, arrival_times

    seed = zlib.crc32(f"{frame.scenario}/{frame.timestamp}".encode())  # a loss draw per frame, the same every run
    link = LinkModel(cfg.link_mbps, cfg.link_delay_ms, cfg.link_loss, seed)
    counts = {"messages": 0, "late": 0, "lost": 0}
    for encoded in encodings:
        if encoded is None or len(encoded.received_maps()) == 0:  # the messages are made here, once
            continue
        arrivals = arrival_times(encoded.message_bytes, [0.0] * len(encoded.message_bytes), link)
        encoded.delivered = [a is not None and a * 1e3 <= cfg.link_budget_ms for a in arrivals]
        counts["messages"] += len(arrivals)
        counts["lost"] += sum(a is None for a in arrivals)
        counts["late"] += sum(a is not None and a * 1e3 > cfg.link_budget_ms for a in arrivals)
    return counts
