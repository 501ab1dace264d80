"""The V2V wire format: one signed, optionally compressed BEV feature map per message.

Byte layout (all integers big-endian; details and rationale in docs/wire-format.md)::

    0      4   magic  b"COFF"
    4      2   u16    protocol version (WIRE_VERSION)
    6      4   u32    header length Lh (<= MAX_HEADER_BYTES)
    10     Lh  header canonical JSON, UTF-8 (sorted keys, no spaces, no NaN)
    10+Lh  Lp  payload (Lp = header["payload_len"]), encoded then compressed
    ...    2   u16    signature length Ls (0 = unsigned)
    ...    Ls  ECDSA P-256 / SHA-256 DER signature over every byte before the u16 above

Decoding never trusts a length before checking it against the limits and the bytes present,
and any failure raises :class:`Rejected` with a :class:`RejectReason`; nothing else escapes.
"""
from __future__ import annotations

import enum
import json
import math
import struct
import time
from dataclasses import asdict, dataclass
from typing import Any

import lz4.frame
import numpy as np
import zstandard
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import ec

from coff.geometry.grid import BEVGrid

MAGIC = b"COFF"
WIRE_VERSION = 4  # 2 added the header's codec and cells, 3 the sparse4 encoding, 4 the bitmap cell index
READ_VERSIONS = (1, 2, 3, 4)
_PREFIX = struct.Struct(">4sHI")  # magic, version, header length
_SIG_LEN = struct.Struct(">H")
MAX_HEADER_BYTES = 4096
MAX_SIGNATURE_BYTES = 128  # a DER P-256 signature is at most 72 bytes
MAX_SCALES = 4096

ENCODINGS = ("dense32", "dense16", "int8", "sparse32", "sparse16", "sparse8", "sparse4")
COMPRESSIONS = ("none", "zstd", "lz4")
LOSSLESS_ENCODINGS = ("dense32", "sparse32")
DEFAULT_ENCODING = "sparse16"
DEFAULT_COMPRESSION = "zstd"
_VALUE_DTYPE = {"dense32": "<f4", "sparse32": "<f4", "dense16": "<f2", "sparse16": "<f2",
                "int8": "i1", "sparse8": "i1", "sparse4": "u1"}
_LEVELS = {"int8": 127, "sparse8": 127, "sparse4": 7}  # symmetric steps each side of 0: 8 bits, 4 bits
_QUANTISED = tuple(_LEVELS)
_SPARSE = ("sparse32", "sparse16", "sparse8", "sparse4")
_SINCE_VERSION = {"sparse4": 3}  # encodings a lower version cannot carry
# A sparse payload's cell index: flat h*W+w per cell (u2/u4, versions 1-3), or one bit per cell of the
# grid (version 4): at 2,400-3,700 selected cells of a 100 x 176 wire grid the bitmap compresses to
# ~0.6 kB against 4.5-6.0 kB of zstd-compressed u2 indices (docs/wire-format.md, "Versions")
BITMAP = "bitmap"
_INDEX_DTYPES = ("u2", "u4", BITMAP)


class RejectReason(str, enum.Enum):
    """Why a received message was refused (the receiver counts each)."""

    MALFORMED = "malformed"
    OVERSIZE = "oversize"
    BOMB = "bomb"
    BAD_SIGNATURE = "bad_signature"
    UNKNOWN_SENDER = "unknown_sender"
    STALE = "stale"
    FUTURE = "future"
    REPLAY = "replay"
    IMPLAUSIBLE_POSE = "implausible_pose"
    GRID_MISMATCH = "grid_mismatch"
    SHAPE_MISMATCH = "shape_mismatch"
    MODEL_MISMATCH = "model_mismatch"
    CODEC_MISMATCH = "codec_mismatch"
    NON_FINITE = "non_finite"
    OUT_OF_BOUNDS = "out_of_bounds"


class Rejected(Exception):
    """A message refused for ``reason``; ``detail`` says what was wrong, for the log."""

    def __init__(self, reason: RejectReason, detail: str = ""):
        self.reason = RejectReason(reason)
        self.detail = detail
        super().__init__(f"{self.reason.value}: {detail}" if detail else self.reason.value)


@dataclass(frozen=True)
class Limits:
    """Caps enforced before anything is allocated (defaults fit a 128x100x176 dense fp32 map: the 360° grid)."""

    max_message_bytes: int = 12 * 2**20
    max_decompressed_bytes: int = 12 * 2**20
    max_elements: int = 2**22  # C*H*W of the decoded tensor


@dataclass(frozen=True)
class MessageHeader:
    """Everything on the wire except the payload bytes and the signature."""

    sender: int
    seq: int
    gen_ns: int  # generation (capture) time, ns, on the sender's clock
    scenario: str
    frame: str  # the dataset frame timestamp, e.g. "000068"
    pose: tuple[float, ...]  # OPV2V [x, y, z, roll, yaw, pitch], m and degrees
    grid: dict  # BEVGrid.to_dict()
    model: str
    shape: tuple[int, int, int]  # (C, H, W) of the decoded map
    dtype: str  # dtype of the decoded map; always "float32" in version 1
    encoding: str
    compression: str
    payload_len: int  # bytes on the wire
    raw_len: int  # bytes after decompression (exactly)
    nnz: int = 0  # non-zero cells, sparse encodings only
    index_dtype: str = ""  # sparse encodings only: "bitmap" (version 4), or "u2" / "u4" flat indices
    scale: tuple[float, ...] = ()  # int8 / sparse8 / sparse4 step: 1 value (per tensor) or C (per channel)
    encode_us: int = 0  # sender time from capture to these bytes (feature + message encode), us
    sent_ns: int = 0  # sender wall clock when the bytes were made (transport latency, not freshness)
    codec: str = ""  # version 2: the channel codec of the payload ("" = the full map, "c32" = 32-value code)
    cells: str = "occupied"  # version 2: which cells the sender kept (coff.v2v.share.MessageConfig.cells)
    version: int = WIRE_VERSION

    def to_json_bytes(self) -> bytes:
        """Canonical JSON: sorted keys, no whitespace, floats as repr (exact round trip)."""
        return json.dumps(asdict(self), sort_keys=True, separators=(",", ":"), allow_nan=False).encode()

    @property
    def bev_grid(self) -> BEVGrid:
        return BEVGrid(**{k: tuple(v) if isinstance(v, list) else v for k, v in self.grid.items()})


@dataclass
class Envelope:
    """A framed message whose header parsed; payload still encoded, signature not yet checked."""

    header: MessageHeader
    signed_bytes: memoryview  # everything the signature covers
    payload: memoryview
    signature: bytes
    size: int  # total bytes on the wire

    def verify(self, public_key: ec.EllipticCurvePublicKey) -> None:
        """Raise Rejected(bad_signature) unless the signature is valid for ``public_key``."""
        if not self.signature:
            raise Rejected(RejectReason.BAD_SIGNATURE, "message is unsigned")
        try:
            public_key.verify(self.signature, bytes(self.signed_bytes), ec.ECDSA(hashes.SHA256()))
        except (InvalidSignature, ValueError, TypeError) as err:
            raise Rejected(RejectReason.BAD_SIGNATURE, f"sender {self.header.sender}: {type(err).__name__}") from None


# --------------------------------------------------------------------------------------------
# encoding

def _index_bytes(header: "MessageHeader") -> int:
    """Bytes of a sparse payload's cell index: a bitmap of the grid, or one flat index per cell."""
    _, H, W = header.shape
    if header.index_dtype == BITMAP:
        return (H * W + 7) // 8
    return header.nnz * (2 if header.index_dtype == "u2" else 4)


def _quantise(values: np.ndarray, per_channel: bool, channel_axis: int, levels: int = 127) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric: q = round(x / step), step = max|x| / levels (per channel or per tensor), q in [-levels, levels]."""
    if per_channel:
        axes = tuple(a for a in range(values.ndim) if a != channel_axis)
        peak = np.abs(values).max(axis=axes) if values.size else np.zeros(values.shape[channel_axis])
    else:
        peak = np.array([np.abs(values).max() if values.size else 0.0])
    step = np.where(peak > 0, peak / float(levels), 1.0).astype(np.float32)
    shape = [1] * values.ndim
    if per_channel:
        shape[channel_axis] = -1
    q = np.clip(np.rint(values / step.reshape(shape)), -levels, levels).astype(np.int8)
    return q, step


def _pack_nibbles(q: np.ndarray) -> np.ndarray:
    """(N, C) int8 in [-7, 7] -> (N, ceil(C / 2)) uint8: channel 2k in the low nibble, 2k+1 in the high one."""
    if q.shape[1] % 2:
        q = np.concatenate([q, np.zeros((len(q), 1), np.int8)], axis=1)  # an odd C: a zero last nibble
    nibbles = q.view(np.uint8) & 0x0F  # two's complement, 4 bits
    return nibbles[:, 0::2] | (nibbles[:, 1::2] << 4)


def _unpack_nibbles(packed: np.ndarray, channels: int) -> np.ndarray:
    """The inverse of :func:`_pack_nibbles`: (N, ceil(C / 2)) uint8 -> (N, C) int8 in [-8, 7]."""
    nibbles = np.stack([packed & 0x0F, packed >> 4], axis=2).reshape(len(packed), 2 * packed.shape[1])[:, :channels]
    return (nibbles.astype(np.int8) ^ 8) - 8  # sign-extend 4 bits


def _cell_value_bytes(encoding: str, channels: int) -> int:
    """Bytes of one sparse cell's values."""
    if encoding == "sparse4":
        return (channels + 1) // 2
    return channels * np.dtype(_VALUE_DTYPE[encoding]).itemsize


def _compress(raw: bytes, compression: str) -> bytes:
    if compression == "zstd":
        return zstandard.ZstdCompressor(level=3).compress(raw)
    if compression == "lz4":
        return lz4.frame.compress(raw)
    return raw


def encode_payload(features: np.ndarray, encoding: str, per_channel: bool = True) -> tuple[bytes, dict]:
    """(C, H, W) float map -> raw payload bytes and the header fields describing them."""
    if encoding not in ENCODINGS:
        raise ValueError(f"unknown encoding {encoding!r}; choose one of {ENCODINGS}")
    fmap = np.ascontiguousarray(features, dtype=np.float32)
    if fmap.ndim != 3:
        raise ValueError(f"feature map must be (C, H, W), got {fmap.shape}")
    C, H, W = fmap.shape
    fields: dict[str, Any] = {"nnz": 0, "index_dtype": "", "scale": ()}
    if encoding in _SPARSE:
        occupancy = np.any(fmap != 0, axis=0).reshape(-1)  # (H*W,) bool, flat h*W+w
        occupied = np.flatnonzero(occupancy)
        values = fmap.reshape(C, H * W)[:, occupied].T  # (nnz, C): one row per occupied cell
        fields.update(nnz=int(len(occupied)), index_dtype=BITMAP)
        if encoding in _QUANTISED:
            q, step = _quantise(values, per_channel, channel_axis=1, levels=_LEVELS[encoding])
            fields["scale"] = tuple(float(s) for s in step)
            value_bytes = (_pack_nibbles(q) if encoding == "sparse4" else q).tobytes()
        else:
            value_bytes = values.astype(_VALUE_DTYPE[encoding]).tobytes()
        raw = np.packbits(occupancy).tobytes() + value_bytes  # bit k (most significant first) = flat cell k
    elif encoding == "int8":
        q, step = _quantise(fmap, per_channel, channel_axis=0)
        fields["scale"] = tuple(float(s) for s in step)
        raw = q.tobytes()
    else:
        raw = fmap.astype(_VALUE_DTYPE[encoding]).tobytes()
    return raw, fields


def encode_message(features, *, sender: int, seq: int, gen_ns: int, scenario: str, frame: str,
                   pose, grid: BEVGrid, model: str, encoding: str = DEFAULT_ENCODING,
                   compression: str = DEFAULT_COMPRESSION, private_key: ec.EllipticCurvePrivateKey | None = None,
                   per_channel: bool = True, encode_us: int = 0, codec: str = "", cells: str = "occupied") -> bytes:
    """Encode, compress and sign one (C, H, W) feature map (or codec payload); returns the bytes to publish.

    ``encode_us`` is the sender's time from capture to the map; the time spent here is added.
    """
    started = time.perf_counter()
    if compression not in COMPRESSIONS:
        raise ValueError(f"unknown compression {compression!r}; choose one of {COMPRESSIONS}")
    fmap = features.detach().cpu().numpy() if hasattr(features, "detach") else np.asarray(features)
    raw, fields = encode_payload(fmap, encoding, per_channel)
    payload = _compress(raw, compression)
    header = MessageHeader(
        sender=int(sender), seq=int(seq), gen_ns=int(gen_ns), scenario=str(scenario), frame=str(frame),
        pose=tuple(float(v) for v in np.asarray(pose, dtype=np.float64).reshape(6)),
        grid=grid.to_dict(), model=str(model), shape=tuple(int(s) for s in fmap.shape), dtype="float32",
        encoding=encoding, compression=compression, payload_len=len(payload), raw_len=len(raw),
        encode_us=int(encode_us + (time.perf_counter() - started) * 1e6), sent_ns=time.time_ns(),
        codec=str(codec), cells=str(cells), **fields)
    header_bytes = header.to_json_bytes()
    if len(header_bytes) > MAX_HEADER_BYTES:
        raise ValueError(f"header of {len(header_bytes)} bytes exceeds {MAX_HEADER_BYTES}")
    signed = _PREFIX.pack(MAGIC, WIRE_VERSION, len(header_bytes)) + header_bytes + payload
    signature = private_key.sign(signed, ec.ECDSA(hashes.SHA256())) if private_key is not None else b""
    return signed + _SIG_LEN.pack(len(signature)) + signature


# --------------------------------------------------------------------------------------------
# decoding: every branch ends in a return or a Rejected

def _reject_constant(name: str):
    raise ValueError(f"non-finite constant {name}")


def _as_int(d: dict, key: str, lo: int = 0, hi: int = 2**63 - 1) -> int:
    v = d[key]
    if type(v) is not int or not lo <= v <= hi:
        raise Rejected(RejectReason.MALFORMED, f"header field {key!r} must be an int in [{lo}, {hi}]")
    return v


def _as_str(d: dict, key: str, max_len: int = 256) -> str:
    v = d[key]
    if type(v) is not str or len(v) > max_len:
        raise Rejected(RejectReason.MALFORMED, f"header field {key!r} must be a string of <= {max_len} chars")
    return v


def _as_floats(d: dict, key: str, n: int | None = None, max_n: int = MAX_SCALES) -> tuple[float, ...]:
    v = d[key]
    ok = type(v) is list and len(v) <= max_n and (n is None or len(v) == n)
    ok = ok and all(type(x) in (int, float) and math.isfinite(x) for x in v)
    if not ok:
        want = f"{n} finite numbers" if n is not None else "a list of finite numbers"
        raise Rejected(RejectReason.MALFORMED, f"header field {key!r} must be {want}")
    return tuple(float(x) for x in v)


_GRID_KEYS = {"x_range", "y_range", "z_range", "cell", "stride"}


def _parse_grid(v) -> dict:
    if type(v) is not dict or set(v) != _GRID_KEYS:
        raise Rejected(RejectReason.MALFORMED, f"header field 'grid' must have keys {sorted(_GRID_KEYS)}")
    grid = {k: list(_as_floats(v, k, 2)) for k in ("x_range", "y_range", "z_range")}
    grid["cell"] = _as_floats({"cell": [v["cell"]]}, "cell", 1)[0]
    grid["stride"] = _as_int(v, "stride", 1, 64)
    return grid


_HEADER_KEYS = {f.name for f in MessageHeader.__dataclass_fields__.values()}
_V2_KEYS = {"codec", "cells"}
_KEYS_OF_VERSION = {1: _HEADER_KEYS - _V2_KEYS, 2: _HEADER_KEYS, 3: _HEADER_KEYS, 4: _HEADER_KEYS}


def parse_header(header_bytes: bytes) -> MessageHeader:
    """Canonical JSON header -> MessageHeader, checking every field's type and range."""
    try:
        return _parse_header(header_bytes)
    except Rejected:
        raise
    except Exception as err:  # e.g. OverflowError from a 4000-digit number in a float field
        raise Rejected(RejectReason.MALFORMED, f"header: {type(err).__name__}") from None


def _parse_header(header_bytes: bytes) -> MessageHeader:
    try:
        d = json.loads(header_bytes.decode("utf-8"), parse_constant=_reject_constant)
    except (ValueError, RecursionError, UnicodeDecodeError) as err:
        raise Rejected(RejectReason.MALFORMED, f"header is not JSON: {type(err).__name__}") from None
    if type(d) is not dict or "version" not in d:
        raise Rejected(RejectReason.MALFORMED, "header is not an object with a version")
    version = _as_int(d, "version", 0, 2**16)
    if version not in READ_VERSIONS:
        raise Rejected(RejectReason.MALFORMED, f"header version {version}: this receiver reads {READ_VERSIONS}")
    if set(d) != _KEYS_OF_VERSION[version]:
        raise Rejected(RejectReason.MALFORMED, f"header keys differ from the version-{version} set")
    if version == 1:  # a full map of every occupied cell: what version 1 could only carry
        d = {**d, "codec": "", "cells": "occupied"}
    shape = d["shape"]
    if type(shape) is not list or len(shape) != 3 or not all(type(s) is int and 1 <= s <= 2**20 for s in shape):
        raise Rejected(RejectReason.MALFORMED, "header field 'shape' must be 3 positive ints")
    encoding, compression = _as_str(d, "encoding"), _as_str(d, "compression")
    if encoding not in ENCODINGS or compression not in COMPRESSIONS:
        raise Rejected(RejectReason.MALFORMED, f"unknown encoding/compression {encoding!r}/{compression!r}")
    if version < _SINCE_VERSION.get(encoding, 1):
        raise Rejected(RejectReason.MALFORMED, f"encoding {encoding} needs version {_SINCE_VERSION[encoding]}")
    if _as_str(d, "dtype") != "float32":
        raise Rejected(RejectReason.MALFORMED, "header field 'dtype' must be 'float32'")
    index_dtype = _as_str(d, "index_dtype")
    if index_dtype not in (_INDEX_DTYPES if encoding in _SPARSE else ("",)):
        raise Rejected(RejectReason.MALFORMED, f"index_dtype {index_dtype!r} does not fit encoding {encoding}")
    if index_dtype == BITMAP and version < 4:
        raise Rejected(RejectReason.MALFORMED, "index_dtype bitmap needs version 4")
    return MessageHeader(
        sender=_as_int(d, "sender", 0, 2**31), seq=_as_int(d, "seq"), gen_ns=_as_int(d, "gen_ns"),
        scenario=_as_str(d, "scenario"), frame=_as_str(d, "frame"), pose=_as_floats(d, "pose", 6),
        grid=_parse_grid(d["grid"]), model=_as_str(d, "model"), shape=tuple(shape), dtype="float32",
        encoding=encoding, compression=compression, payload_len=_as_int(d, "payload_len"),
        raw_len=_as_int(d, "raw_len"), nnz=_as_int(d, "nnz"), index_dtype=index_dtype,
        scale=_as_floats(d, "scale"), encode_us=_as_int(d, "encode_us"),
        sent_ns=_as_int(d, "sent_ns"), codec=_as_str(d, "codec", 16), cells=_as_str(d, "cells", 64), version=version)


def parse_envelope(data: bytes, limits: Limits = Limits()) -> Envelope:
    """Split the frame into header, payload and signature; no payload decoding, no crypto."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise Rejected(RejectReason.MALFORMED, f"message must be bytes, got {type(data).__name__}")
    view = memoryview(data).cast("B") if isinstance(data, memoryview) else memoryview(data)
    size = len(view)
    if size > limits.max_message_bytes:
        raise Rejected(RejectReason.OVERSIZE, f"{size} bytes > max {limits.max_message_bytes}")
    if size < _PREFIX.size + _SIG_LEN.size:
        raise Rejected(RejectReason.MALFORMED, f"{size} bytes is shorter than the fixed prefix")
    magic, version, header_len = _PREFIX.unpack_from(view, 0)
    if magic != MAGIC:
        raise Rejected(RejectReason.MALFORMED, "bad magic")
    if version not in READ_VERSIONS:
        raise Rejected(RejectReason.MALFORMED, f"protocol version {version}: this receiver reads {READ_VERSIONS}")
    if header_len > MAX_HEADER_BYTES or _PREFIX.size + header_len + _SIG_LEN.size > size:
        raise Rejected(RejectReason.MALFORMED, f"header length {header_len} does not fit")
    header_end = _PREFIX.size + header_len
    header = parse_header(bytes(view[_PREFIX.size:header_end]))
    if header.version != version:
        raise Rejected(RejectReason.MALFORMED, f"header version {header.version} != prefix version {version}")
    payload_end = header_end + header.payload_len
    if payload_end + _SIG_LEN.size > size:
        raise Rejected(RejectReason.MALFORMED, f"payload length {header.payload_len} exceeds the message")
    (sig_len,) = _SIG_LEN.unpack_from(view, payload_end)
    if sig_len > MAX_SIGNATURE_BYTES or payload_end + _SIG_LEN.size + sig_len != size:
        raise Rejected(RejectReason.MALFORMED, f"signature length {sig_len} does not match the message end")
    return Envelope(header=header, signed_bytes=view[:payload_end], payload=view[header_end:payload_end],
                    signature=bytes(view[payload_end + _SIG_LEN.size:]), size=size)


def expected_raw_len(header: MessageHeader) -> int:
    """Exact decompressed payload size implied by shape, encoding and nnz."""
    C, H, W = header.shape
    if header.encoding in _SPARSE:
        return _index_bytes(header) + header.nnz * _cell_value_bytes(header.encoding, C)
    return C * H * W * np.dtype(_VALUE_DTYPE[header.encoding]).itemsize


def _check_sizes(header: MessageHeader, limits: Limits) -> None:
    C, H, W = header.shape
    if C * H * W > limits.max_elements:
        raise Rejected(RejectReason.OVERSIZE, f"shape {header.shape} exceeds {limits.max_elements} elements")
    if header.encoding in _SPARSE:
        if header.nnz > H * W:
            raise Rejected(RejectReason.MALFORMED, f"nnz {header.nnz} > H*W {H * W}")
        if header.index_dtype == "u2" and H * W > 2**16:
            raise Rejected(RejectReason.MALFORMED, "u2 indices cannot address this grid")
    elif header.nnz:
        raise Rejected(RejectReason.MALFORMED, "nnz set for a dense encoding")
    if header.encoding in _QUANTISED:
        if len(header.scale) not in (1, C) or not all(s > 0 for s in header.scale):
            raise Rejected(RejectReason.MALFORMED, f"{header.encoding} needs 1 or {C} positive scales")
    elif header.scale:
        raise Rejected(RejectReason.MALFORMED, "scale set for a float encoding")
    if header.raw_len != expected_raw_len(header):
        raise Rejected(RejectReason.MALFORMED, f"raw_len {header.raw_len} != {expected_raw_len(header)}")
    if header.raw_len > limits.max_decompressed_bytes:
        raise Rejected(RejectReason.BOMB, f"declared {header.raw_len} bytes > max {limits.max_decompressed_bytes}")
    if header.compression == "none" and header.payload_len != header.raw_len:
        raise Rejected(RejectReason.MALFORMED, "uncompressed payload length != raw_len")


def _decompress(payload: memoryview, header: MessageHeader) -> bytes:
    """Decompress to exactly ``raw_len`` bytes; more output is a bomb, less is malformed."""
    cap = header.raw_len
    if header.compression == "none":
        return bytes(payload)
    try:
        if header.compression == "zstd":
            dctx = zstandard.ZstdDecompressor(max_window_size=1 << 23)  # bounds decoder memory too
            reader = dctx.stream_reader(bytes(payload), read_across_frames=False)
            chunks, total = [], 0
            while total <= cap:  # read at most cap + 1 bytes: one byte more proves a bomb
                chunk = reader.read(min(cap + 1 - total, 1 << 20))
                if not chunk:
                    break
                chunks.append(chunk)
                total += len(chunk)
            raw = b"".join(chunks)
        else:
            dctx = lz4.frame.LZ4FrameDecompressor()
            raw = dctx.decompress(bytes(payload), max_length=cap + 1)
            if len(raw) <= cap and not dctx.eof:
                raise Rejected(RejectReason.MALFORMED, "lz4 frame is truncated")
    except Rejected:
        raise
    except Exception as err:  # the codecs raise their own error types (and RuntimeError) on junk
        raise Rejected(RejectReason.MALFORMED, f"{header.compression} payload: {type(err).__name__}") from None
    if len(raw) > cap:
        raise Rejected(RejectReason.BOMB, f"payload decompresses beyond the declared {cap} bytes")
    if len(raw) != cap:
        raise Rejected(RejectReason.MALFORMED, f"payload decompresses to {len(raw)} bytes, header says {cap}")
    return raw


def decode_payload(envelope: Envelope, limits: Limits = Limits()) -> np.ndarray:
    """Decompress and decode the payload into a (C, H, W) float32 map (sizes checked first)."""
    h = envelope.header
    _check_sizes(h, limits)
    raw = _decompress(envelope.payload, h)
    C, H, W = h.shape
    value_dtype = np.dtype(_VALUE_DTYPE[h.encoding])
    if h.encoding in _SPARSE:
        cells = _cell_index(raw, h)
        row = _cell_value_bytes(h.encoding, C) // value_dtype.itemsize  # one row per cell
        values = np.frombuffer(raw, dtype=value_dtype, offset=_index_bytes(h)).reshape(h.nnz, row)
        if h.encoding == "sparse4":
            values = _unpack_nibbles(values, C)
        values = values.astype(np.float32)
        if h.encoding in _QUANTISED:
            values *= np.asarray(h.scale, dtype=np.float32)[None, :]
        fmap = np.zeros((C, H * W), dtype=np.float32)
        fmap[:, cells] = values.T
        return fmap.reshape(C, H, W)
    fmap = np.frombuffer(raw, dtype=value_dtype).reshape(C, H, W).astype(np.float32)
    if h.encoding == "int8":
        fmap *= np.asarray(h.scale, dtype=np.float32).reshape(-1, 1, 1)
    return fmap


def _cell_index(raw: bytes, h: MessageHeader) -> np.ndarray:
    """(nnz,) increasing flat cells of a sparse payload, checked against the header."""
    _, H, W = h.shape
    if h.index_dtype == BITMAP:
        bits = np.unpackbits(np.frombuffer(raw, dtype=np.uint8, count=_index_bytes(h)))
        if bits[H * W:].any():
            raise Rejected(RejectReason.MALFORMED, "cell bitmap sets bits past the grid's H*W cells")
        cells = np.flatnonzero(bits[:H * W])
        if len(cells) != h.nnz:
            raise Rejected(RejectReason.MALFORMED, f"cell bitmap holds {len(cells)} cells, header nnz {h.nnz}")
        return cells
    cells = np.frombuffer(raw, dtype=">" + h.index_dtype, count=h.nnz).astype(np.int64)
    if h.nnz and (cells[-1] >= H * W or np.any(np.diff(cells) <= 0)):
        raise Rejected(RejectReason.MALFORMED, "sparse indices must be strictly increasing and < H*W")
    return cells


def decode_message(data: bytes, public_key: ec.EllipticCurvePublicKey | None = None,
                   limits: Limits = Limits()) -> tuple[MessageHeader, np.ndarray]:
    """Parse, verify (when a key is given) and decode; raises only Rejected."""
    try:
        envelope = parse_envelope(data, limits)
        if public_key is not None:
            envelope.verify(public_key)
        return envelope.header, decode_payload(envelope, limits)
    except Rejected:
        raise
    except Exception as err:  # a last line of defence: an unforeseen bug must not crash a vehicle
        raise Rejected(RejectReason.MALFORMED, f"unexpected {type(err).__name__}: {err}") from None
