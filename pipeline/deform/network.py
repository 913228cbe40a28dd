"""Deformation network Ψ(p, τ) -> (R, S, t, η) per control node (the paper's MLP).

Input: NeRF-style positional encoding of the node's rest position p and of the time
(mapped to 2τ - 1 in [-1, 1]). A ReLU MLP (width x depth, input re-injected at the skip
layers) feeds four linear heads:

- rotation: a quaternion residual Δq (wxyz), R = normalize((1, 0, 0, 0) + Δq);
- strain: 6 numbers s, S = I + sym(s) (xx, yy, zz, xy, xz, yz);
- translation t (world units; the node's displacement);
- rigidity: η = sigmoid(a + eta_bias_init).

All heads start at zero weight and zero bias, so at step 0 the network outputs exactly
R = I, S = I, t = 0 for every node and time, and η = sigmoid(eta_bias_init) (0.5 by
default; at the identity pose η has no effect, since LBS and DQS agree there).

The module only holds parameters and evaluates Ψ; skinning lives in ``skinning.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from jaxtyping import Float
from torch import Tensor, nn

from pipeline.conventions.rotations import quat_normalize, quat_rotate
from pipeline.deform.errors import DeformError
from pipeline.deform.transforms import NodeTransforms, symmetric_from_6


@dataclass(frozen=True)
class DeformNetConfig:
    """Deformation MLP. The paper gives no sizes; these follow Deformable 3D Gaussians.

    width, depth: hidden layer width and number of hidden layers.
    skips: hidden layers (0-based) whose input is concatenated with the encoded input.
    pos_freqs, time_freqs: positional-encoding octaves for p and τ (0 = raw input only).
    eta_bias_init: initial logit of η (η = sigmoid(eta_bias_init) at step 0).
    pivot: None = each node's rotation turns space about the node (its translation head is
      its whole motion); a point c = the rotation turns the node about c as well, t becoming
      t_head + (R − I)(p − c): the paper's F_p v + t_p about an origin at c, so a part that
      turns rigidly is one rotation and one translation shared by its nodes.
    """

    width: int = 256
    depth: int = 8
    skips: tuple[int, ...] = (4,)
    pos_freqs: int = 8
    time_freqs: int = 6
    eta_bias_init: float = 0.0
    pivot: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if self.width < 1 or self.depth < 1:
            raise DeformError(
                f"DeformNetConfig width/depth must be >= 1, got {self.width}/{self.depth}"
            )
        if self.pos_freqs < 0 or self.time_freqs < 0:
            raise DeformError("DeformNetConfig pos_freqs/time_freqs must be >= 0")
        if any(not 0 < s < self.depth for s in self.skips):
            raise DeformError(f"DeformNetConfig.skips must lie in (0, depth), got {self.skips}")
        if not math.isfinite(self.eta_bias_init):
            raise DeformError(
                f"DeformNetConfig.eta_bias_init must be finite, got {self.eta_bias_init}"
            )
        if self.pivot is not None and (
            len(self.pivot) != 3 or not all(math.isfinite(float(c)) for c in self.pivot)
        ):
            raise DeformError(f"DeformNetConfig.pivot must be 3 finite numbers, got {self.pivot}")

    def to_dict(self) -> dict:
        return {
            "width": self.width,
            "depth": self.depth,
            "skips": list(self.skips),
            "pos_freqs": self.pos_freqs,
            "time_freqs": self.time_freqs,
            "eta_bias_init": self.eta_bias_init,
            "pivot": None if self.pivot is None else [float(c) for c in self.pivot],
        }

    @classmethod
    def from_dict(cls, d: dict) -> DeformNetConfig:
        d = dict(d)
        d["skips"] = tuple(d.get("skips", (4,)))
        if d.get("pivot") is not None:
            d["pivot"] = tuple(float(c) for c in d["pivot"])
        return cls(**d)


def positional_encoding(x: Float[Tensor, "*B D"], n_freqs: int) -> Float[Tensor, "*B E"]:
    """[x, sin(2^k π x), cos(2^k π x) for k < n_freqs]; E = D (1 + 2 n_freqs)."""
    if n_freqs == 0:
        return x
    freqs = (2.0 ** torch.arange(n_freqs, dtype=x.dtype, device=x.device)) * math.pi
    xf = x[..., None, :] * freqs[:, None]  # [*B, L, D]
    enc = torch.cat([torch.sin(xf), torch.cos(xf)], dim=-1).flatten(-2)
    return torch.cat([x, enc], dim=-1)


class DeformationNetwork(nn.Module):
    """Ψ(p, τ): node rest positions [P, 3] and times [T] (or a scalar) -> NodeTransforms."""

    def __init__(self, config: DeformNetConfig = DeformNetConfig()) -> None:
        super().__init__()
        if not isinstance(config, DeformNetConfig):
            raise DeformError(f"config must be a DeformNetConfig, got {type(config).__name__}")
        self.config = config
        in_dim = 3 * (1 + 2 * config.pos_freqs) + (1 + 2 * config.time_freqs)
        self.in_dim = in_dim
        layers = []
        for i in range(config.depth):
            d_in = in_dim if i == 0 else config.width
            if i in config.skips:
                d_in += in_dim
            layers.append(nn.Linear(d_in, config.width))
        self.layers = nn.ModuleList(layers)
        self.head_rot = nn.Linear(config.width, 4)
        self.head_strain = nn.Linear(config.width, 6)
        self.head_trans = nn.Linear(config.width, 3)
        self.head_eta = nn.Linear(config.width, 1)
        # not in the state dict: the config carries it (net.pt files without one load too)
        pivot = torch.tensor(config.pivot if config.pivot is not None else (0.0, 0.0, 0.0))
        self.register_buffer("pivot", pivot, persistent=False)
        self.reset_heads()

    def reset_heads(self) -> None:
        """Zero the output heads (identity deformation); η's bias from the config."""
        for head in (self.head_rot, self.head_strain, self.head_trans, self.head_eta):
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)
        nn.init.constant_(self.head_eta.bias, self.config.eta_bias_init)

    def encode(self, p: Float[Tensor, "P 3"], tau: Float[Tensor, " T"]) -> Float[Tensor, "T P E"]:
        pe = positional_encoding(p, self.config.pos_freqs)  # [P, Ep]
        te = positional_encoding((2.0 * tau - 1.0)[:, None], self.config.time_freqs)  # [T, Et]
        T, P = tau.shape[0], p.shape[0]
        return torch.cat([pe.expand(T, P, -1), te[:, None, :].expand(T, P, -1)], dim=-1)

    def forward(self, p: Float[Tensor, "P 3"], tau: Float[Tensor, "*T"] | float) -> NodeTransforms:
        if not isinstance(p, Tensor) or p.ndim != 2 or p.shape[1] != 3:
            got = tuple(p.shape) if isinstance(p, Tensor) else type(p).__name__
            raise DeformError(f"p must be a tensor of shape (P, 3), got {got}")
        ref = self.head_rot.weight
        p = p.to(device=ref.device, dtype=ref.dtype)
        tau_t = torch.as_tensor(tau, dtype=ref.dtype, device=ref.device)
        if tau_t.ndim > 1:
            raise DeformError(f"tau must be a scalar or 1-D, got shape {tuple(tau_t.shape)}")
        single = tau_t.ndim == 0
        tau_t = tau_t.reshape(-1)
        x = self.encode(p, tau_t)
        h = x
        for i, layer in enumerate(self.layers):
            if i in self.config.skips:
                h = torch.cat([h, x], dim=-1)
            h = torch.relu(layer(h))
        dq = self.head_rot(h)
        identity = torch.zeros_like(dq)
        identity[..., 0] = 1.0
        quat = quat_normalize(identity + dq)
        eye = torch.eye(3, dtype=h.dtype, device=h.device)
        S = eye + symmetric_from_6(self.head_strain(h))
        t = self.head_trans(h)
        if self.config.pivot is not None:
            arm = p - self.pivot.to(p.dtype)
            t = t + quat_rotate(quat, arm.expand_as(t)) - arm
        eta = torch.sigmoid(self.head_eta(h)[..., 0])
        out = NodeTransforms(quat_wxyz=quat, S=S, t=t, eta=eta)
        if single:
            out = NodeTransforms(out.quat_wxyz[0], out.S[0], out.t[0], out.eta[0])
        return out
