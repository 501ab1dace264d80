"""What a sender puts in its message (issue #20): which cells, through which codec, in which encoding.

Two ways to shrink a message, alone or together (docs/wire-format.md):

* **spatial selection** (in the spirit of Where2comm): the sender keeps the occupied cells near
  what its own head finds likely to hold a car (score >= ``select_score``, dilated by
  ``select_margin`` cells); optionally, in the cells a receiver asked for because it cannot see
  them (its empty cells, moved into the sender's grid), a lower score ``request`` suffices;
* a **learned channel codec** (:mod:`coff.model.codec`), when the detector has one: the message
  carries its ``wire_channels`` code per cell, the receiver restores the full map.

A setting is written as a spec string, e.g. ``sparse8,select=0.3:2,request=0.1`` (``coff eval --message``).
:func:`compose` runs on the sender, :func:`restore` on the receiver; both sides of
:func:`round_trip` are what ``coff eval`` scores.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from coff.fusion.pipeline import BROADCAST_METHOD_WEIGHTS
from coff.fusion.warp import warp_batch
from coff.geometry.grid import BEVGrid
from coff.v2v.message import (COMPRESSIONS, DEFAULT_COMPRESSION, DEFAULT_ENCODING, ENCODINGS, MessageHeader,
                              decode_message, encode_message)
from coff.v2v.wire_sizes import SIGNATURE_BYTES

ALL_CELLS = "occupied"  # the header's ``cells`` of a message without selection
# What the V2V nodes send by default (docs/benchmarks.md "Message settings"): 4-bit values of the
# cells near what the sender's own head scores a car >= 0.05, on the codec weights of BROADCAST_WEIGHTS
BROADCAST_ENCODING, BROADCAST_SELECT = "sparse4", "0.05:2"
BROADCAST_MESSAGE = f"{BROADCAST_ENCODING},select={BROADCAST_SELECT}"
BROADCAST_WEIGHTS = {m: BROADCAST_METHOD_WEIGHTS[m] for m in ("ego", "fcooper", "coff", "attfuse")}  # the nodes' --fusion


@dataclass(frozen=True)
class MessageConfig:
    """One message setting; the defaults send every occupied cell of the full map, sparse16 + zstd."""

    encoding: str = DEFAULT_ENCODING
    compression: str = DEFAULT_COMPRESSION
    select_score: float | None = None  # None: every occupied cell
    select_margin: int = 2  # cells of dilation around the selected ones
    request: float | None = None  # the score that suffices in the cells the receiver cannot see (its request)

    def __post_init__(self):
        if self.encoding not in ENCODINGS:
            raise ValueError(f"message encoding {self.encoding!r}: choose one of {ENCODINGS}")
        if self.compression not in COMPRESSIONS:
            raise ValueError(f"message compression {self.compression!r}: choose one of {COMPRESSIONS}")
        if self.select_score is not None and not 0 <= self.select_score <= 1:
            raise ValueError(f"message select score {self.select_score}: expected a score in [0, 1]")
        if not 0 <= self.select_margin <= 16:
            raise ValueError(f"message select margin {self.select_margin}: expected 0-16 cells")
        if self.request is not None and (self.select_score is None or not 0 <= self.request <= self.select_score):
            raise ValueError("message request=SCORE lowers a selection's score where the receiver cannot see: "
                             "give select=SCORE too, and a request score in [0, that score]")

    @classmethod
    def parse(cls, spec: str) -> "MessageConfig":
        """``ENCODING[,COMPRESSION][,select=SCORE[:MARGIN]][,request=SCORE]`` (any order; ``full`` = defaults)."""
        fields: dict = {}
        for token in (t.strip() for t in spec.split(",") if t.strip()):
            if token == "full":
                continue
            if token in ENCODINGS:
                fields["encoding"] = token
            elif token in COMPRESSIONS:
                fields["compression"] = token
            elif token.startswith("request="):
                try:
                    fields["request"] = float(token[len("request="):])
                except ValueError:
                    raise ValueError(f"message {spec!r}: {token!r} must be request=SCORE (e.g. request=0.1)") from None
            elif token.startswith("select="):
                score, _, margin = token[len("select="):].partition(":")
                try:
                    fields["select_score"] = float(score)
                    if margin:
                        fields["select_margin"] = int(margin)
                except ValueError:
                    raise ValueError(f"message {spec!r}: {token!r} must be select=SCORE or select=SCORE:MARGIN "
                                     f"(e.g. select=0.3:2)") from None
            else:
                raise ValueError(f"message {spec!r}: unknown part {token!r} (encodings {', '.join(ENCODINGS)}; "
                                 f"compressions {', '.join(COMPRESSIONS)}; select=SCORE[:MARGIN]; request=SCORE; full)")
        return cls(**fields)

    @property
    def name(self) -> str:
        """The canonical spec string (parses back to this config)."""
        parts = [self.encoding, self.compression]
        if self.select_score is not None:
            parts.append(f"select={self.select_score:g}:{self.select_margin}")
        if self.request is not None:
            parts.append(f"request={self.request:g}")
        return ",".join(parts)

    @property
    def cells(self) -> str:
        """The header's ``cells`` field: which cells the rule kept."""
        if self.select_score is None:
            return ALL_CELLS
        kept = f"score>={self.select_score:g}+{self.select_margin}"
        return kept if self.request is None else f"{kept};requested:score>={self.request:g}"


def sender_message(encoding: str, compression: str, select: str) -> MessageConfig:
    """The message of the sender node's flags: ``select`` is ``SCORE[:MARGIN]`` or ``all`` (every occupied cell)."""
    parts = [encoding, compression] + ([] if select == "all" else [f"select={select}"])
    return MessageConfig.parse(",".join(parts))


def codec_name(detector) -> str:
    """The header's ``codec`` field for this detector: "" (full map) or ``c<wire_channels>``."""
    return "" if detector.codec is None else f"c{detector.codec.wire_channels}"


def wire_shape(detector) -> tuple[int, int, int]:
    """(c, H, W) of the payload this detector's senders put on the wire."""
    channels = detector.cfg.channels if detector.codec is None else detector.codec.wire_channels
    return (int(channels), *detector.cfg.grid.map_shape)


@torch.no_grad()
def cell_scores(detector, fmap: Tensor) -> Tensor:
    """(H, W): the sender's own head's car score of each cell (its best anchor).

    In eager torch only the class convolution runs (after the RPN with split "extractor"): the box and
    direction maps are never read here, and the class map is the same as the full head's.  An installed
    inference runtime runs its exported head graph whole.
    """
    from coff.model.runtime import backend_of

    if backend_of(detector) == "torch" and "head" not in vars(detector):  # the class's own head: take its cls part
        x = fmap[None] if detector.rpn is None else detector.rpn(fmap[None])
        logits = detector.anchor_head.conv_cls(x)
    else:
        logits = detector.head(fmap[None]).cls
    return torch.sigmoid(logits[0]).amax(dim=0)


def dilated(cells: Tensor, margin: int) -> Tensor:
    """(H, W) bool cells grown by ``margin`` cells in every direction (a (2 margin + 1)^2 square)."""
    if not margin:
        return cells
    grown = F.max_pool2d(cells.float()[None, None], kernel_size=2 * margin + 1, stride=1, padding=margin)
    return grown[0, 0] > 0


def confident_cells(detector, fmap: Tensor, score: float, margin: int) -> Tensor:
    """(H, W) bool: cells where the sender's own head scores a car >= ``score``, dilated by ``margin`` cells."""
    return dilated(cell_scores(detector, fmap) >= score, margin)


@torch.no_grad()
def requested_cells(receiver_map: Tensor, T_receiver_to_sender: np.ndarray, grid: BEVGrid) -> Tensor:
    """(H, W) bool in the sender's grid: cells the receiver cannot see (its map empty there or out of its range)."""
    seen = (receiver_map != 0).any(dim=0, keepdim=True).to(receiver_map.dtype)[None]  # (1, 1, H, W)
    seen_by_sender_cell, inside = warp_batch(seen, [T_receiver_to_sender], grid, "nearest")
    return ~((seen_by_sender_cell[0, 0] > 0) & inside[0].bool())


@torch.no_grad()
def compose(detector, fmap: Tensor, cfg: MessageConfig, request: Tensor | None = None) -> np.ndarray:
    """The sender's (C, H, W) map -> the (c, H, W) payload it sends: selected cells, through its codec."""
    keep = None
    if cfg.select_score is not None:
        scores = cell_scores(detector, fmap)  # one head pass, whatever the rule
        keep = dilated(scores >= cfg.select_score, cfg.select_margin)
        if cfg.request is not None and request is not None:
            keep = keep | (dilated(scores >= cfg.request, cfg.select_margin) & request.to(keep.device))
    if detector.codec is not None:
        payload = detector.codec.compress_map(fmap, keep)
    else:
        payload = fmap if keep is None else fmap * keep.to(fmap.dtype)
    return payload.detach().cpu().numpy()


@torch.no_grad()
def restore(detector, header: MessageHeader, payload: np.ndarray) -> np.ndarray:
    """A decoded (c, H, W) payload -> the (C, H, W) map the receiver fuses (codec restored when it was used)."""
    if not header.codec:
        return payload
    code = torch.from_numpy(np.ascontiguousarray(payload)).to(detector.device)
    return detector.codec.restore_map(code).cpu().numpy()


def round_trip(detector, fmap: Tensor, cfg: MessageConfig, request: Tensor | None = None, **header) -> tuple[Tensor, int]:
    """What a receiver fuses from a sender's map under ``cfg``, and the message's size in bytes (unsigned + 72)."""
    data = encode_message(compose(detector, fmap, cfg, request), codec=codec_name(detector), cells=cfg.cells,
                          encoding=cfg.encoding, compression=cfg.compression, **{**_EVAL_HEADER, **header},
                          grid=detector.cfg.grid, model=detector.model_id)
    decoded_header, payload = decode_message(data)
    restored = torch.from_numpy(restore(detector, decoded_header, payload)).to(fmap.device)
    return restored, len(data) + SIGNATURE_BYTES


_EVAL_HEADER = {"sender": 1, "seq": 0, "gen_ns": 0, "scenario": "eval", "frame": "000000", "pose": np.zeros(6)}

