"""Messages as older senders framed them: a version-4 message re-framed at version 1, 2 or 3.

Versions 1-3 index a sparse payload's cells with flat u2/u4 integers where version 4 writes a bitmap;
version 1 has no ``codec`` or ``cells`` in its header.  The payload is re-encoded, compressed again
and (with a key) signed again, so a receiver sees exactly what such a sender put on the air.
"""
from __future__ import annotations

import json
import struct

from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import ec

from coff.v2v.message import _cell_index, _compress, _decompress, _index_bytes, parse_envelope


def as_version(data: bytes, version: int, key=None) -> bytes:
    """``data`` (a version-4 message) as a version-``version`` sender would have framed it."""
    envelope = parse_envelope(data)
    header = json.loads(bytes(envelope.signed_bytes[10:len(envelope.signed_bytes) - len(envelope.payload)]))
    raw = _decompress(envelope.payload, envelope.header)
    if header["index_dtype"] == "bitmap":
        _, H, W = header["shape"]
        index_dtype = "u2" if H * W <= 2**16 else "u4"
        cells = _cell_index(raw, envelope.header).astype(">" + index_dtype)
        raw = cells.tobytes() + raw[_index_bytes(envelope.header):]
        header["index_dtype"] = index_dtype
    payload = _compress(raw, header["compression"])
    header.update(version=version, raw_len=len(raw), payload_len=len(payload))
    if version == 1:
        header = {k: v for k, v in header.items() if k not in ("codec", "cells")}
    header_bytes = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    signed = struct.pack(">4sHI", b"COFF", version, len(header_bytes)) + header_bytes + payload
    signature = key.sign(signed, ec.ECDSA(hashes.SHA256())) if key is not None else b""
    return signed + struct.pack(">H", len(signature)) + signature
