"""Sizes on the V2V wire that both the messages (:mod:`coff.v2v.share`) and the evaluation's byte
counts (:mod:`coff.eval.bandwidth`) add, kept in the lower stage so the evaluation imports it."""
from __future__ import annotations

SIGNATURE_BYTES = 72  # upper bound of a DER ECDSA P-256 signature, added to unsigned wire sizes
