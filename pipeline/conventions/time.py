"""Frame index -> normalised time tau in [0, 1]."""

from __future__ import annotations

import numpy as np


def frame_times(n_frames: int) -> np.ndarray:
    """tau_i = i / (T - 1) for i in 0..T-1; a single frame has tau = 0."""
    if not isinstance(n_frames, int | np.integer) or n_frames < 1:
        raise ValueError(f"n_frames must be a positive integer, got {n_frames!r}")
    if n_frames == 1:
        return np.zeros(1, dtype=np.float32)
    return (np.arange(n_frames, dtype=np.float64) / (n_frames - 1)).astype(np.float32)
