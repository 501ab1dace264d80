"""What each cooperation method puts on the air per frame, in bytes.

The paper's argument for feature fusion is bandwidth: raw points (Cooper) are large, a feature
map is "a fraction of the original data size", and boxes (late fusion) are tiny.  The functions
here count payload bytes from formulas (no framing); :func:`wire_bytes` measures a real signed
V2V message (:mod:`coff.v2v.message`, default sparse16 + zstd) when that module is present.
:func:`payload_bytes` counts one frame's payloads for its record, :func:`bandwidth_summary` the
means over the records for metrics.json.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from coff.v2v.wire_sizes import SIGNATURE_BYTES  # the signature's upper bound, added to unsigned wire sizes

FLOAT32_BYTES = 4
FLOAT16_BYTES = 2
POINT_FIELDS = 4  # x, y, z, intensity
BOX_FIELDS_ON_WIRE = 8  # 7-DoF box + score, float32
LINK_RATE_BPS = 27e6  # the paper's 27 Mbit/s DSRC-class link
FRAME_RATE_HZ = 10.0
LINK_BUDGET_BYTES = int(LINK_RATE_BPS / FRAME_RATE_HZ / 8)  # 2.7 Mbit = 337,500 bytes per frame


def raw_points_bytes(n_points: int) -> int:
    """Bytes of a raw cloud sent as float32 (x, y, z, intensity): Cooper's payload."""
    return int(n_points) * POINT_FIELDS * FLOAT32_BYTES


def dense_map_bytes(shape: tuple[int, int, int], bytes_per_value: int = FLOAT32_BYTES) -> int:
    """Bytes of a dense (C, H, W) feature map at ``bytes_per_value`` per element."""
    c, h, w = shape
    return int(c) * int(h) * int(w) * int(bytes_per_value)


def cell_bitmap_bytes(n_cells: int) -> int:
    """Bytes of a one-bit-per-cell occupancy bitmap of ``n_cells`` cells (the wire's cell index)."""
    return (int(n_cells) + 7) // 8


def sparse_map_bytes(n_nonzero_cells: int, shape: tuple[int, int, int],
                     bytes_per_value: int = FLOAT16_BYTES) -> int:
    """Bytes of a cell-sparse map, uncompressed: a bitmap of the H x W cells, then C values per non-zero cell.

    Cell-sparse (not element-sparse) because the encoder zeroes whole background cells, so a cell
    is either empty or carries all C channels.  The layout is the wire's (docs/wire-format.md).
    """
    c, h, w = shape
    return cell_bitmap_bytes(h * w) + int(n_nonzero_cells) * int(c) * int(bytes_per_value)


def nonzero_cells(feature_map) -> int:
    """Number of (H, W) cells with any non-zero channel in a (C, H, W) map (numpy or torch)."""
    if hasattr(feature_map, "detach"):
        return int((feature_map.detach() != 0).any(dim=0).sum().item())
    return int(np.count_nonzero(np.any(np.asarray(feature_map) != 0, axis=0)))


def boxes_bytes(n_boxes: int) -> int:
    """Bytes of a box list sent as float32 (x, y, z, l, w, h, yaw, score): late fusion's payload."""
    return int(n_boxes) * BOX_FIELDS_ON_WIRE * FLOAT32_BYTES


def wire_bytes(feature_map, grid) -> int | None:
    """Size of a real V2V message (default encoding and compression, signed) carrying ``feature_map``.

    None when :mod:`coff.v2v.message` is not available.  The message is built unsigned and the
    signature's upper bound is added, so no key is needed.
    """
    try:
        from coff.v2v import message
    except ImportError:
        return None
    data = message.encode_message(feature_map, sender=1, seq=0, gen_ns=0, scenario="eval", frame="000000",
                                  pose=np.zeros(6), grid=grid, model="eval")
    return len(data) + SIGNATURE_BYTES  # ``data`` already ends with the u16 signature length (0)


def map_payloads(feature_map, grid=None) -> dict[str, int]:
    """Bytes of one sender's map under each encoding: dense32, dense16, sparse32, sparse16 (+ wire)."""
    shape = tuple(int(s) for s in feature_map.shape)
    cells = nonzero_cells(feature_map)
    sizes = {
        "dense32": dense_map_bytes(shape, FLOAT32_BYTES),
        "dense16": dense_map_bytes(shape, FLOAT16_BYTES),
        "sparse32": sparse_map_bytes(cells, shape, FLOAT32_BYTES),
        "sparse16": sparse_map_bytes(cells, shape, FLOAT16_BYTES),
    }
    if grid is not None:
        wire = wire_bytes(feature_map, grid)
        if wire is not None:
            sizes["wire"] = wire
    return sizes


def fits_link(bytes_per_frame: float, budget: int = LINK_BUDGET_BYTES) -> bool:
    """Whether a payload of ``bytes_per_frame`` fits the 27 Mbit/s, 10 Hz budget (NaN -> False)."""
    return bool(not math.isnan(bytes_per_frame) and bytes_per_frame <= budget)


def megabits(n_bytes: float) -> float:
    """Bytes -> Mbit (10^6 bits), for the report."""
    return n_bytes * 8 / 1e6


# ----------------------------------------------------------------------------- per frame and summary

MAP_ENCODINGS = ("dense32", "dense16", "sparse16", "sparse32")


def payload_bytes(sender_points: Sequence[int], sender_maps, sender_detections: Sequence, grid) -> dict[str, int]:
    """Bytes the receiver gets this frame, per payload kind, summed over the senders used.

    ``sender_points``: each sender's cloud size (Cooper); ``sender_maps``: the (K, C, H, W) maps as
    sent (the F-Cooper weights'); ``sender_detections``: each sender's own boxes (late fusion).
    """
    out = {"early": sum(raw_points_bytes(n) for n in sender_points)}
    for sender_map in sender_maps:
        for name, size in map_payloads(sender_map, grid).items():
            out[name] = out.get(name, 0) + size
    for name in MAP_ENCODINGS:
        out.setdefault(name, 0)
    out["late"] = sum(boxes_bytes(len(d)) for d in sender_detections)
    out["n_senders"] = len(sender_points)
    return out


def bandwidth_summary(records: Sequence, main: Sequence[str], feature_methods: Sequence[str]) -> dict:
    """Mean bytes per frame per method, per encoding, and whether each fits the 2.7 Mbit budget.

    ``records``: FrameRecords (their ``payload_bytes``); ``feature_methods``: the variants of
    ``main`` that send a feature map.
    """
    def mean_of(key: str) -> float:
        values = [r.payload_bytes.get(key, 0) for r in records]
        return float(np.mean(values)) if values else 0.0

    present = lambda key: any(key in r.payload_bytes for r in records)
    feature_key = "message" if present("message") else "wire" if present("wire") else "sparse16"
    per_method = {"ego": 0.0, "late": mean_of("late"), "early": mean_of("early")}
    per_method.update({m: mean_of(feature_key) for m in feature_methods if m in main})
    encodings = {k: mean_of(k) for k in ("dense32", "dense16", "sparse32", "sparse16", "wire", "message")
                 if present(k)}
    senders = float(np.mean([r.payload_bytes.get("n_senders", 0) for r in records])) if records else 0.0

    def per_message(key: str) -> float:
        values = [r.payload_bytes.get(key, 0) / r.payload_bytes["n_senders"] for r in records
                  if r.payload_bytes.get("n_senders")]
        return float(np.mean(values)) if values else 0.0

    payload_key = {"late": "late", "early": "early", **{m: feature_key for m in per_method if m not in ("ego", "late", "early")}}
    per_sender = {m: (per_message(payload_key[m]) if m in payload_key else 0.0) for m in per_method}
    per_sender.update({f"map {k}": per_message(k) for k in encodings})
    link = {k: int(sum(r.link.get(k, 0) for r in records)) for k in ("messages", "late", "lost")}
    link["frames_with_late_or_lost"] = int(sum(1 for r in records if r.link.get("late") or r.link.get("lost")))
    return {
        "link": link if any(r.link for r in records) else None,
        "per_method": per_method, "feature_encoding": feature_key, "encodings": encodings,
        "per_sender_message": per_sender,
        "mean_senders_per_frame": senders, "budget_bytes_per_frame": LINK_BUDGET_BYTES,
        "fits_budget": {k: fits_link(v) for k, v in {**per_method, **encodings}.items()},
        "fits_budget_per_sender": {k: fits_link(v) for k, v in per_sender.items()},
    }
