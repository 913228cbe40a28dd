"""The renderer's result type, its root exception and the constants every backend shares.

The constants are the spec: the reference, the Numba kernels and the input preparation all
read them from here, so a change to one changes all of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from jaxtyping import Float
from torch import Tensor

Backend = Literal["auto", "reference", "cpu", "cuda"]
BACKENDS: tuple[str, ...] = ("auto", "reference", "cpu", "cuda")

NEAR_PLANE = 0.01  # Gaussians whose camera-space depth is below this are culled
EPS2D = 0.3  # low-pass filter: added to the diagonal of every 2D covariance (px²)
ALPHA_MIN = 1.0 / 255.0  # a Gaussian is skipped at a pixel where its alpha is below this
ALPHA_MAX = 0.99  # per-pixel alpha is clamped to this
T_MIN = 1e-4  # compositing stops before the transmittance would fall below this
TILE = 16  # tile side of the fast path (does not change the image)


class RenderError(ValueError):
    """Invalid input to the renderer (shape, dtype, device, value) or an unusable backend."""


@dataclass(frozen=True)
class RenderOutput:
    """One rendered view.

    ``rgb`` is composited over the background: ``sum_i w_i c_i + T_final * background``
    with ``w_i = alpha_i T_i``. ``alpha`` is ``1 - T_final``. ``depth`` is the accumulated
    camera-space depth ``sum_i w_i z_i`` (not divided by alpha, like gsplat's "D" mode);
    ``expected_depth`` divides it by alpha.
    """

    rgb: Float[Tensor, "H W C"]
    alpha: Float[Tensor, "H W 1"]
    depth: Float[Tensor, "H W 1"]

    @property
    def expected_depth(self) -> Float[Tensor, "H W 1"]:
        """Depth normalised by alpha; 0 where nothing was drawn."""
        a = self.alpha
        return torch.where(a > 1e-10, self.depth / a.clamp_min(1e-10), torch.zeros_like(a))
