"""Helpers of the resumable training loops (refine, dynamic): the learning-rate schedule
and the RNG state a checkpoint carries, so that a resumed run continues exactly."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


def lr_factor(step: int, total: int, final: float) -> float:
    """Learning-rate factor of a training loop: exponential decay from 1 to ``final`` over
    the run (stateless, so a resumed run is exact)."""
    return 1.0 if total <= 1 else final ** (step / (total - 1))


def rng_state(np_rng: np.random.Generator, torch_gen: torch.Generator | None = None) -> dict:
    """RNG state as checkpoint-safe values (tensors, ints, strings): the stage's own
    generators plus torch's and numpy's global ones."""
    legacy: Any = np.random.get_state()
    out: dict[str, Any] = {
        "torch_global": torch.get_rng_state(),
        "numpy_global": {
            "kind": str(legacy[0]),
            "keys": torch.from_numpy(np.asarray(legacy[1], dtype=np.int64)),
            "pos": int(legacy[2]),
            "has_gauss": int(legacy[3]),
            "cached": float(legacy[4]),
        },
        "numpy_gen": _to_plain(np_rng.bit_generator.state),
    }
    if torch_gen is not None:
        out["torch_gen"] = torch_gen.get_state()
    return out


def restore_rng_state(
    state: dict, np_rng: np.random.Generator, torch_gen: torch.Generator | None = None
) -> None:
    """Inverse of :func:`rng_state`."""
    torch.set_rng_state(state["torch_global"])
    g = state["numpy_global"]
    np.random.set_state(
        (g["kind"], g["keys"].numpy().astype(np.uint32), g["pos"], g["has_gauss"], g["cached"])
    )
    np_rng.bit_generator.state = state["numpy_gen"]
    if torch_gen is not None and "torch_gen" in state:
        torch_gen.set_state(state["torch_gen"])


def _to_plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _to_plain(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return torch.from_numpy(x.copy())
    if isinstance(x, np.integer):
        return int(x)
    return x
