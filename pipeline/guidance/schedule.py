"""Which diffusion timesteps SDS draws: a range of fractions of the model's training
timesteps that may move linearly over the run (threestudio's ``[start_step, start, end,
end_step]`` annealing, written as fractions of the stage's steps)."""

from __future__ import annotations

import torch
from torch import Tensor

from pipeline.guidance.errors import GuidanceError


def timestep_range(
    step: int,
    total: int,
    start: tuple[float, float],
    end: tuple[float, float] | None = None,
    anneal: tuple[float, float] = (0.0, 1.0),
) -> tuple[float, float]:
    """The (low, high) fractions at ``step`` of ``total``: ``start`` until the fraction
    ``anneal[0]`` of the steps, then linear to ``end`` at ``anneal[1]``, then ``end``
    (``end=None``: ``start`` throughout)."""
    if end is None or total <= 0:
        return start
    a, b = anneal
    p = step / total
    u = 1.0 if b <= a else min(1.0, max(0.0, (p - a) / (b - a)))
    return (start[0] + u * (end[0] - start[0]), start[1] + u * (end[1] - start[1]))


def sample_timesteps(
    n: int, t_range: tuple[float, float], num_train: int, generator: torch.Generator
) -> Tensor:
    """``n`` integer timesteps uniform in [int(N·low), int(N·high)] (N = ``num_train``),
    drawn from ``generator`` (CPU), as threestudio's min/max step."""
    lo, hi = t_range
    if not 0.0 <= lo <= hi <= 1.0:
        raise GuidanceError(f"timestep range must satisfy 0 <= low <= high <= 1, got {t_range}")
    t_min = int(num_train * lo)
    t_max = min(int(num_train * hi), num_train - 1)
    t_min = min(t_min, t_max)
    return torch.randint(t_min, t_max + 1, (n,), generator=generator, dtype=torch.long)
