"""Early (point-level, Cooper) fusion: senders' points moved into the receiver frame and merged."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from coff.geometry.transforms import transform_points


def merge_points(receiver_points: np.ndarray, sender_points: Sequence[np.ndarray],
                 T_sender_to_receiver: Sequence[np.ndarray]) -> np.ndarray:
    """(N, 4) receiver points + senders' (N_k, 4) points in the receiver frame -> one (sum N, 4) cloud.

    The encoder crops the merged cloud to the receiver's grid, so nothing is cropped here.
    """
    if len(sender_points) != len(T_sender_to_receiver):
        raise ValueError(f"{len(sender_points)} sender clouds but {len(T_sender_to_receiver)} transforms")
    moved = [transform_points(p, T) for p, T in zip(sender_points, T_sender_to_receiver)]
    return np.concatenate([np.asarray(receiver_points, dtype=np.float32), *moved]).astype(np.float32, copy=False)
