"""Fuzzing: random and mutated messages (versions 1, 3 and 4, full maps and codec payloads) raise nothing but
Rejected (>= 10,000 examples in all)."""
import json
import struct

import numpy as np
import torch
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import ec
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import pose_to_matrix
from coff.model.codec import ChannelCodec
from coff.v2v.checks import CheckConfig, MessageChecker, ReceiverSpec
from coff.v2v.keys import TrustStore, generate_private_key
from coff.v2v.message import Limits, Rejected, decode_message, encode_message
from wire_versions import as_version

# A small map keeps each example fast; the decoder's logic does not depend on the size.
SHAPE = (8, 20, 16)
GRID = BEVGrid(x_range=(0.0, 12.8), y_range=(-8.0, 8.0), cell=0.4, stride=2)
KEY = generate_private_key()
LIMITS = Limits(max_message_bytes=200_000, max_decompressed_bytes=200_000, max_elements=100_000)
SETTINGS = dict(deadline=None, suppress_health_check=list(HealthCheck), database=None)


def _valid(encoding: str, compression: str) -> bytes:
    rng = np.random.default_rng(1)
    fmap = (np.maximum(rng.normal(0, 1, SHAPE), 0) * (rng.random(SHAPE[1:]) < 0.2)).astype(np.float32)
    return encode_message(fmap, sender=1, seq=3, gen_ns=10**18, scenario="s", frame="000070",
                          pose=[1, 2, 1.9, 0, 10, 0], grid=GRID, model="m", encoding=encoding,
                          compression=compression, private_key=KEY)


CODE_SHAPE = (4, *SHAPE[1:])  # a channel codec's payload: 4 values per cell, of either sign
CODEC = ChannelCodec(SHAPE[0], CODE_SHAPE[0])


def _valid_code(encoding: str) -> bytes:
    rng = np.random.default_rng(2)
    code = (rng.normal(0, 1, CODE_SHAPE) * (rng.random(SHAPE[1:]) < 0.1)).astype(np.float32)
    return encode_message(code, sender=1, seq=4, gen_ns=10**18, scenario="s", frame="000071",
                          pose=[1, 2, 1.9, 0, 10, 0], grid=GRID, model="m", encoding=encoding, compression="zstd",
                          private_key=KEY, codec="c4", cells="score>=0.3+2;requested:score>=0.1")


VALID = [_valid(e, c) for e in ("dense32", "int8", "sparse16", "sparse8", "sparse4") for c in ("none", "zstd", "lz4")]
VALID_V1 = [as_version(_valid(e, "zstd"), 1, KEY) for e in ("sparse16", "int8")]
VALID_V3 = [as_version(_valid(e, "zstd"), 3, KEY) for e in ("sparse16", "sparse4")]
VALID_CODE = [_valid_code(e) for e in ("sparse16", "sparse8", "sparse4", "dense16")]


def _decode_only_rejected(data: bytes) -> None:
    try:
        decode_message(data, limits=LIMITS)  # unsigned path: exercises every decoder branch
    except Rejected:
        pass
    try:
        decode_message(data, KEY.public_key(), limits=LIMITS)
    except Rejected:
        pass


@settings(max_examples=3000, **SETTINGS)
@given(st.binary(max_size=2048))
def test_random_bytes(data):
    _decode_only_rejected(data)
    _decode_only_rejected(b"COFF\x00\x01" + data)


@st.composite
def mutated(draw):
    data = bytearray(draw(st.sampled_from(VALID + VALID_V1 + VALID_V3 + VALID_CODE)))
    kind = draw(st.sampled_from(["flip", "truncate", "extend", "length", "splice", "field"]))
    if kind == "flip":
        for _ in range(draw(st.integers(1, 8))):
            pos = draw(st.integers(0, len(data) - 1))
            data[pos] ^= 1 << draw(st.integers(0, 7))
    elif kind == "truncate":
        data = data[:draw(st.integers(0, len(data) - 1))]
    elif kind == "extend":
        data += draw(st.binary(min_size=1, max_size=64))
    elif kind == "length":  # rewrite the header-length, a JSON length field, or the signature length
        target = draw(st.sampled_from(["header_len", "payload_len", "raw_len", "nnz", "sig_len"]))
        value = draw(st.one_of(st.integers(0, 2**32 - 1), st.integers(-5, 5)))
        if target == "header_len":
            struct.pack_into(">I", data, 6, value % 2**32)
        elif target == "sig_len":
            struct.pack_into(">H", data, len(data) - 2 - _sig_len(data), value % 2**16)
        else:
            data = bytearray(_edit_json_int(bytes(data), target, value))
    elif kind == "field":  # a version-2 string field, or the version, rewritten (header_len now lies)
        key = draw(st.sampled_from([b'"codec":"', b'"cells":"', b'"version":']))
        start = data.find(key)
        if start >= 0:
            data[start + len(key):start + len(key) + draw(st.integers(0, 8))] = draw(st.binary(max_size=12))
    else:  # splice a random chunk in the middle
        pos = draw(st.integers(0, len(data)))
        data[pos:pos + draw(st.integers(0, 32))] = draw(st.binary(max_size=32))
    return bytes(data)


def _sig_len(data: bytes) -> int:
    for n in range(64, 73):  # the DER signature is 70-72 bytes; find the one that closes the message
        if len(data) >= n + 2 and struct.unpack_from(">H", data, len(data) - n - 2)[0] == n:
            return n
    return 0


def _edit_json_int(data: bytes, field: str, value: int) -> bytes:
    key = f'"{field}":'.encode()
    start = data.find(key)
    if start < 0:
        return data
    start += len(key)
    end = start
    while data[end:end + 1].isdigit():
        end += 1
    return data[:start] + str(value).encode() + data[end:]  # header_len now lies too, as it would


@settings(max_examples=5000, **SETTINGS)
@given(mutated())
def test_mutated_messages(data):
    _decode_only_rejected(data)


@settings(max_examples=2000, **SETTINGS)
@given(mutated())
def test_mutated_messages_through_the_checker(data):
    trust = TrustStore({1: KEY.public_key()})
    check = MessageChecker(trust, ReceiverSpec(GRID, "m", SHAPE),
                           CheckConfig(window_ms=1e12, max_message_bytes=200_000, max_decompressed_bytes=200_000))
    try:
        check.check(data, 10**18, pose_to_matrix([0, 0, 1.9, 0, 0, 0]))
    except Rejected:
        assert sum(check.rejections.values()) == 1


@settings(max_examples=1500, **SETTINGS)
@given(mutated())
def test_mutated_messages_through_a_codec_receiver(data):
    trust = TrustStore({1: KEY.public_key()})
    restore = lambda header, payload: CODEC.restore(torch.from_numpy(payload)[None])[0].detach().numpy()
    check = MessageChecker(trust, ReceiverSpec(GRID, "m", CODE_SHAPE, codec="c4", restore=restore),
                           CheckConfig(window_ms=1e12, max_message_bytes=200_000, max_decompressed_bytes=200_000))
    try:
        accepted = check.check(data, 10**18, pose_to_matrix([0, 0, 1.9, 0, 0, 0]))
        assert accepted.features.shape == SHAPE and accepted.features.min() >= 0  # restored, as fused
    except Rejected:
        assert sum(check.rejections.values()) == 1


def test_unmutated_messages_decode():
    for data in VALID + VALID_V1 + VALID_V3:
        header, fmap = decode_message(data, KEY.public_key(), limits=LIMITS)
        assert fmap.shape == SHAPE and header.seq == 3
    assert {decode_message(d)[0].version for d in VALID_V1} == {1}
    assert {decode_message(d)[0].index_dtype for d in VALID_V3} == {"u2"}
    for encoding, old in zip(("sparse16", "sparse4"), VALID_V3):  # the same map in versions 3 and 4
        assert np.array_equal(decode_message(old)[1], decode_message(_valid(encoding, "zstd"))[1])
    for data in VALID_CODE:
        header, code = decode_message(data, KEY.public_key(), limits=LIMITS)
        assert code.shape == CODE_SHAPE and header.codec == "c4" and header.cells.startswith("score>=0.3")
