"""Image losses and metrics against the reference frame: RGB / mask L2, PSNR, mask IoU."""

from __future__ import annotations

import math

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor


def _hw(name: str, x: Tensor, channels: int | None) -> Tensor:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if channels == 1 and x.ndim == 3 and x.shape[-1] == 1:
        x = x[..., 0]
    want = 2 if channels == 1 else 3
    if x.ndim != want or (channels not in (None, 1) and x.shape[-1] != channels):
        raise ValueError(
            f"{name} must be [H, W{'' if channels == 1 else ', C'}], got {tuple(x.shape)}"
        )
    return x


def rgb_l2(pred: Float[Tensor, "H W 3"], target: Float[Tensor, "H W 3"]) -> Float[Tensor, ""]:
    """Mean squared RGB error (the paper's reference loss before its weight)."""
    p, t = _hw("pred", pred, 3), _hw("target", target, 3)
    if p.shape != t.shape:
        raise ValueError(f"pred {tuple(p.shape)} and target {tuple(t.shape)} differ in shape")
    return torch.mean((p - t.to(p)) ** 2)


def mask_l2(pred_alpha: Tensor, target_mask: Tensor) -> Float[Tensor, ""]:
    """Mean squared error between rendered alpha [H, W(, 1)] and the mask [H, W(, 1)]."""
    p, t = _hw("pred_alpha", pred_alpha, 1), _hw("target_mask", target_mask, 1)
    if p.shape != t.shape:
        raise ValueError(f"pred_alpha {tuple(p.shape)} and target {tuple(t.shape)} differ")
    return torch.mean((p - t.to(p)) ** 2)


def _blur(x: Tensor, sigma: float) -> Tensor:
    """[1, 1, H, W] blurred by a normalised Gaussian of ``sigma`` px (separable, radius 3σ,
    zero outside the image)."""
    r = int(math.ceil(3 * sigma))
    u = torch.arange(-r, r + 1, dtype=x.dtype, device=x.device)
    k = torch.exp(-0.5 * (u / sigma) ** 2)
    k = k / k.sum()
    x = torch.nn.functional.conv2d(x, k.view(1, 1, 1, -1), padding=(0, r))
    return torch.nn.functional.conv2d(x, k.view(1, 1, -1, 1), padding=(r, 0))


def mask_blur_l2(
    pred_alpha: Tensor, target_mask: Tensor, levels: int, px: float = 1.0
) -> Float[Tensor, ""]:
    """Mean over levels l = 1..``levels`` of the mean squared error between the rendered alpha
    and the mask, both blurred by a Gaussian of σ = ``px`` · 2^l pixels. ‖Bp − Bt‖² =
    ‖Bp‖² + ‖Bt‖² − 2⟨Bp, Bt⟩ with ‖Bp‖² unchanged by a shift, so a part whose silhouette
    misses its target by a few σ is pulled towards it, where the full-resolution L2 only
    thins it."""
    p, t = _hw("pred_alpha", pred_alpha, 1), _hw("target_mask", target_mask, 1)
    if p.shape != t.shape:
        raise ValueError(f"pred_alpha {tuple(p.shape)} and target {tuple(t.shape)} differ")
    if levels < 1 or not px > 0:
        raise ValueError(f"levels must be >= 1 and px > 0, got {levels}, {px}")
    d = (p - t.to(p))[None, None]
    out = p.new_zeros(())
    for level in range(1, levels + 1):
        out = out + torch.mean(_blur(d, px * 2.0**level) ** 2)
    return out / levels


def psnr(pred: np.ndarray | Tensor, target: np.ndarray | Tensor) -> float:
    """Peak signal-to-noise ratio in dB for images in [0, 1] (inf when identical)."""
    p = pred.detach().cpu().double().numpy() if isinstance(pred, Tensor) else np.asarray(pred)
    t = target.detach().cpu().double().numpy() if isinstance(target, Tensor) else np.asarray(target)
    if p.shape != t.shape:
        raise ValueError(f"pred {p.shape} and target {t.shape} differ in shape")
    mse = float(np.mean((p.astype(np.float64) - t.astype(np.float64)) ** 2))
    return math.inf if mse == 0 else -10.0 * math.log10(mse)


def mask_iou(pred: np.ndarray | Tensor, target: np.ndarray | Tensor, thr: float = 0.5) -> float:
    """IoU of ``pred > thr`` and ``target > thr`` (1.0 when both are empty)."""
    p = pred.detach().cpu().numpy() if isinstance(pred, Tensor) else np.asarray(pred)
    t = target.detach().cpu().numpy() if isinstance(target, Tensor) else np.asarray(target)
    p, t = np.squeeze(p) > thr, np.squeeze(t) > thr
    if p.shape != t.shape:
        raise ValueError(f"pred {p.shape} and target {t.shape} differ in shape")
    union = np.logical_or(p, t).sum()
    return 1.0 if union == 0 else float(np.logical_and(p, t).sum() / union)
