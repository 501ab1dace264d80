"""Wire format: round trips per encoding, exact byte layout, size and bomb limits."""
import json
import struct

import lz4.frame
import numpy as np
import pytest
import zstandard

from coff.geometry.grid import BEVGrid
from coff.v2v.keys import generate_private_key
from wire_versions import as_version
from coff.v2v.message import (COMPRESSIONS, ENCODINGS, LOSSLESS_ENCODINGS, MAGIC, Limits, MessageHeader,
                              Rejected, RejectReason, WIRE_VERSION, decode_message, encode_message, parse_envelope)

SHAPE = (128, 100, 88)
POSE = [10.0, -3.5, 1.9, 0.5, 33.3, -1.0]
KEY = generate_private_key()


def sparse_map(seed: int = 0, occupancy: float = 0.15) -> np.ndarray:
    """A ReLU-like (C, H, W) map whose background cells (~85 %) are exactly zero."""
    rng = np.random.default_rng(seed)
    occupied = rng.random(SHAPE[1:]) < occupancy
    return (np.maximum(rng.normal(0.3, 1.0, SHAPE), 0) * occupied).astype(np.float32)


def message(fmap=None, **kw) -> bytes:
    args = dict(sender=2, seq=7, gen_ns=123456789, scenario="town", frame="000068", pose=POSE,
                grid=BEVGrid(), model="pillars-abc", private_key=KEY)
    args.update(kw)
    return encode_message(sparse_map() if fmap is None else fmap, **args)


@pytest.mark.parametrize("encoding", ENCODINGS)
@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_round_trip_every_encoding(encoding, compression):
    fmap = sparse_map()
    header, decoded = decode_message(message(fmap, encoding=encoding, compression=compression), KEY.public_key())
    assert decoded.shape == SHAPE and decoded.dtype == np.float32
    assert header.sender == 2 and header.seq == 7 and header.frame == "000068" and header.pose == tuple(POSE)
    assert header.bev_grid == BEVGrid()
    if encoding in LOSSLESS_ENCODINGS:
        assert np.array_equal(decoded, fmap)
    else:
        levels = {"int8": 127, "sparse8": 127, "sparse4": 7}.get(encoding)
        step = np.abs(fmap).max(axis=(1, 2)) / (levels or 1)  # the per-channel step bounds the error
        tol = step[:, None, None] / 2 + 1e-6 if levels else np.abs(fmap) * 2**-10 + 1e-7
        assert np.all(np.abs(decoded - fmap) <= tol)
    quantised = encoding in ("int8", "sparse8", "sparse4")
    assert np.array_equal(decoded == 0, fmap == 0) or quantised  # background stays exactly zero
    assert np.all(decoded[:, ~np.any(fmap != 0, axis=0)] == 0)


def test_byte_layout_matches_the_documented_format():
    data = message(encoding="sparse16", compression="none")
    magic, version, header_len = struct.unpack_from(">4sHI", data, 0)
    assert magic == MAGIC == b"COFF" and version == WIRE_VERSION == 4
    header = json.loads(data[10:10 + header_len])
    assert list(header) == sorted(header)  # canonical: sorted keys
    payload_end = 10 + header_len + header["payload_len"]
    (sig_len,) = struct.unpack_from(">H", data, payload_end)
    assert payload_end + 2 + sig_len == len(data) and 64 <= sig_len <= 72  # DER P-256
    occupied = np.any(sparse_map() != 0, axis=0).reshape(-1)
    bitmap_bytes = 100 * 88 // 8  # one bit per cell, most significant bit first
    bits = np.unpackbits(np.frombuffer(data, dtype=np.uint8, count=bitmap_bytes, offset=10 + header_len))
    assert header["index_dtype"] == "bitmap" and header["nnz"] == occupied.sum() and np.array_equal(bits, occupied)
    assert header["raw_len"] == header["payload_len"] == bitmap_bytes + occupied.sum() * 128 * 2


def test_sparse_beats_dense_and_default_fits_the_link():
    sizes = {enc: len(message(encoding=enc, compression="zstd")) for enc in ENCODINGS}
    assert sizes["sparse16"] < sizes["dense16"] and sizes["sparse8"] < sizes["int8"]
    assert len(message()) <= 337_500  # the default (sparse16 + zstd) fits 27 Mbit/s at 10 Hz


def test_sparse4_packs_two_values_per_byte_low_nibble_first():
    fmap = np.zeros((3, 4, 5), np.float32)
    fmap[:, 1, 2] = [7.0, -7.0, 3.0]  # per-channel steps 1, 1, 3/7: codes 7, -7, 7
    fmap[:, 3, 4] = [-1.0, 2.0, -3.0]  # codes -1, 2, -7
    data = message(fmap, encoding="sparse4", compression="none", grid=BEVGrid(x_range=(0.0, 4.0), y_range=(0.0, 3.2)))
    header = parse_envelope(data).header
    payload = bytes(parse_envelope(data).payload)
    assert header.nnz == 2 and header.raw_len == 3 + 2 * 2 and header.version == 4
    # 20 cells, 3 bitmap bytes: flat cells 7 and 19 set, most significant bit first, 4 pad bits
    assert payload[:3] == bytes([0b00000001, 0b00000000, 0b00010000])
    # cell (1, 2): low nibble 7, high nibble -7 = 0x9; then 7 and a zero pad nibble
    # cell (3, 4): -1 = 0xF and 2; then -7 = 0x9 and the pad
    assert payload[3:] == bytes([0x97, 0x07, 0x2F, 0x09])
    _, decoded = decode_message(data)
    np.testing.assert_allclose(decoded, fmap, atol=1e-6)


def test_sparse4_is_half_of_sparse8_and_no_older_version_carries_it():
    fmap = sparse_map()
    raw = {e: parse_envelope(message(fmap, encoding=e, compression="none")).header.raw_len for e in ("sparse8", "sparse4")}
    nnz = parse_envelope(message(fmap, encoding="sparse4")).header.nnz
    assert raw == {"sparse8": 1100 + nnz * 128, "sparse4": 1100 + nnz * 64}  # a 1,100-byte bitmap of 100 x 88
    base = parse_envelope(as_version(message(fmap, encoding="sparse4", compression="none"), 3))
    header = MessageHeader(**{**base.header.__dict__, "version": 2}).to_json_bytes()
    forged = struct.pack(">4sHI", MAGIC, 2, len(header)) + header + bytes(base.payload) + struct.pack(">H", 0)
    with pytest.raises(Rejected, match="needs version 3") as err:
        decode_message(forged)
    assert err.value.reason is RejectReason.MALFORMED


@pytest.mark.parametrize("encoding", ["sparse16", "sparse4"])
def test_version_3_flat_indices_read_as_the_same_map(encoding):
    new = message(encoding=encoding)
    old = as_version(new, 3, KEY)
    header = parse_envelope(old).header
    value_bytes = {"sparse16": 256, "sparse4": 64}[encoding]
    assert header.version == 3 and header.index_dtype == "u2" and header.raw_len == header.nnz * (2 + value_bytes)
    assert np.array_equal(decode_message(old, KEY.public_key())[1], decode_message(new)[1])
    assert len(new) < len(old)  # the bitmap is the smaller index once compressed


def _reframed(data: bytes, raw: bytes, **header_changes) -> bytes:
    """``data`` with its uncompressed payload replaced by ``raw`` (header fields changed), unsigned."""
    base = parse_envelope(data).header
    header = MessageHeader(**{**base.__dict__, **header_changes, "payload_len": len(raw), "raw_len": len(raw)})
    header_bytes = header.to_json_bytes()
    return struct.pack(">4sHI", MAGIC, header.version, len(header_bytes)) + header_bytes + raw + struct.pack(">H", 0)


def test_a_bitmap_that_disagrees_with_its_header_is_malformed():
    fmap = np.zeros((2, 3, 5), np.float32)  # 15 cells: a 2-byte bitmap with one pad bit
    fmap[:, 0, 1] = [1.0, 2.0]
    grid = BEVGrid(x_range=(0.0, 4.0), y_range=(0.0, 2.4))
    data = message(fmap, encoding="sparse32", compression="none", grid=grid)
    raw = bytes(parse_envelope(data).payload)
    assert raw[:2] == bytes([0b01000000, 0]) and decode_message(data)[1][1, 0, 1] == 2.0
    cases = {"a pad bit set": (bytes([0b01000000, 0b00000001]) + raw[2:], {}, "past the grid"),
             "two cells, nnz 1": (bytes([0b01100000, 0]) + raw[2:], {}, "holds 2 cells"),
             "a bitmap at version 3": (raw, {"version": 3}, "needs version 4")}
    for name, (forged_raw, changes, reason) in cases.items():
        with pytest.raises(Rejected, match=reason) as err:
            decode_message(_reframed(data, forged_raw, **changes))
        assert err.value.reason is RejectReason.MALFORMED, name


def test_per_tensor_int8_has_one_scale():
    header, decoded = decode_message(message(encoding="int8", per_channel=False))
    assert len(header.scale) == 1 and np.abs(decoded - sparse_map()).max() <= header.scale[0] / 2 + 1e-6


def test_oversize_message_refused_before_parsing():
    with pytest.raises(Rejected) as err:
        parse_envelope(b"COFF" + bytes(200), Limits(max_message_bytes=100))
    assert err.value.reason is RejectReason.OVERSIZE


def _forge(header_changes: dict, payload: bytes) -> bytes:
    """A message with a hand-made payload; header built from a valid one."""
    base = parse_envelope(message(compression="none")).header
    fields = {**base.__dict__, **header_changes, "payload_len": len(payload)}
    header = MessageHeader(**fields).to_json_bytes()
    return struct.pack(">4sHI", MAGIC, WIRE_VERSION, len(header)) + header + payload + struct.pack(">H", 0)


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_decompression_bomb_refused(compression):
    honest = parse_envelope(message(compression="none")).header
    bomb_raw = bytes(honest.raw_len * 50)  # 50x the declared size, compresses to a few KB
    packed = zstandard.ZstdCompressor().compress(bomb_raw) if compression == "zstd" else lz4.frame.compress(bomb_raw)
    assert len(packed) < honest.raw_len
    with pytest.raises(Rejected) as err:
        decode_message(_forge({"compression": compression}, packed))
    assert err.value.reason is RejectReason.BOMB


def test_declared_size_over_limit_is_refused_before_decompressing():
    data = message(encoding="dense32", compression="zstd")
    with pytest.raises(Rejected) as err:
        decode_message(data, limits=Limits(max_decompressed_bytes=1_000_000))
    assert err.value.reason is RejectReason.BOMB


def test_length_and_index_lies_are_malformed():
    header = parse_envelope(message(compression="none")).header
    cases = [
        _forge({"raw_len": header.raw_len + 1}, bytes(header.raw_len + 1)),  # raw_len disagrees with nnz
        _forge({"nnz": 8801}, bytes(8801 * 258)),  # more cells than the grid has
        _forge({}, b"\xff\xff" * header.nnz + bytes(header.raw_len - 2 * header.nnz)),  # index >= H*W
        _forge({}, bytes(header.raw_len)),  # indices not strictly increasing
    ]
    for data in cases:
        with pytest.raises(Rejected) as err:
            decode_message(data)
        assert err.value.reason in (RejectReason.MALFORMED, RejectReason.BOMB, RejectReason.OVERSIZE)


def test_signature_detects_any_flipped_bit_and_wrong_key():
    data = bytearray(message())
    other = generate_private_key()
    with pytest.raises(Rejected) as err:
        decode_message(bytes(data), other.public_key())
    assert err.value.reason is RejectReason.BAD_SIGNATURE
    data[len(data) // 2] ^= 0x10  # in the payload: framing still parses
    with pytest.raises(Rejected) as err:
        decode_message(bytes(data), KEY.public_key())
    assert err.value.reason is RejectReason.BAD_SIGNATURE
