"""Per-node local deformations (R, S, t, η), batched over optional leading frame axes.

Node p maps a point x near it to ``R S (x - p) + p + t`` (node-centred: R and S act about
the node, t moves the node). ``S`` is the (symmetric) strain of the polar decomposition
F = R S; ``η`` in [0, 1] is the local rigidity (how much DQS the hybrid skinning uses).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from jaxtyping import Float
from torch import Tensor

from pipeline.conventions.rotations import matrix_to_quat, quat_identity, quat_to_matrix
from pipeline.deform.errors import DeformError


def symmetric_from_6(x: Float[Tensor, "*B 6"]) -> Float[Tensor, "*B 3 3"]:
    """(xx, yy, zz, xy, xz, yz) -> the symmetric 3x3 matrix with those entries."""
    if not isinstance(x, Tensor) or x.shape[-1] != 6:
        got = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise DeformError(f"x must be a tensor with last dimension 6, got {got}")
    xx, yy, zz, xy, xz, yz = x.unbind(-1)
    rows = [
        torch.stack([xx, xy, xz], -1),
        torch.stack([xy, yy, yz], -1),
        torch.stack([xz, yz, zz], -1),
    ]
    return torch.stack(rows, -2)


@dataclass(frozen=True)
class NodeTransforms:
    """Local deformation of P nodes for ``*T`` leading frames (zero or more axes).

    quat_wxyz: unit rotation quaternions [*T, P, 4]; S: strain [*T, P, 3, 3];
    t: node translation [*T, P, 3]; eta: rigidity in [0, 1], [*T, P].
    """

    quat_wxyz: Float[Tensor, "*T P 4"]
    S: Float[Tensor, "*T P 3 3"]
    t: Float[Tensor, "*T P 3"]
    eta: Float[Tensor, "*T P"]

    def __post_init__(self) -> None:
        for name in ("quat_wxyz", "S", "t", "eta"):
            x = getattr(self, name)
            if not isinstance(x, Tensor) or not x.is_floating_point():
                got = x.dtype if isinstance(x, Tensor) else type(x).__name__
                raise DeformError(f"NodeTransforms.{name} must be a float tensor, got {got}")
        lead = tuple(self.eta.shape)
        want = {
            "quat_wxyz": (*lead, 4),
            "S": (*lead, 3, 3),
            "t": (*lead, 3),
        }
        for name, shape in want.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise DeformError(
                    f"NodeTransforms.{name} must have shape {shape} to match eta {lead}, got {got}"
                )
        if len(lead) < 1:
            raise DeformError("NodeTransforms.eta must have at least the node axis P")

    @property
    def n_nodes(self) -> int:
        return int(self.eta.shape[-1])

    @property
    def frame_shape(self) -> tuple[int, ...]:
        """The leading (frame) axes, ``()`` for a single unbatched pose."""
        return tuple(self.eta.shape[:-1])

    def rotation_matrices(self) -> Float[Tensor, "*T P 3 3"]:
        return quat_to_matrix(self.quat_wxyz)

    @classmethod
    def identity(
        cls,
        n_nodes: int,
        frame_shape: tuple[int, ...] = (),
        *,
        eta: float = 0.5,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> NodeTransforms:
        """R = I, S = I, t = 0 and a constant η."""
        shape = (*frame_shape, n_nodes)
        eye = torch.eye(3, dtype=dtype, device=device).expand(*shape, 3, 3).clone()
        return cls(
            quat_wxyz=quat_identity(*shape, dtype=dtype, device=device),
            S=eye,
            t=torch.zeros(*shape, 3, dtype=dtype, device=device),
            eta=torch.full(shape, float(eta), dtype=dtype, device=device),
        )

    @classmethod
    def from_world_rigid(
        cls,
        R: Float[Tensor, "*T P 3 3"],
        t_world: Float[Tensor, "*T P 3"],
        node_positions: Float[Tensor, "P 3"],
        *,
        eta: float | Tensor = 1.0,
    ) -> NodeTransforms:
        """Node transforms from world-frame rigid motions x -> R x + t_world (S = I).

        The node-centred translation is t = R p + t_world - p (the node's displacement).
        """
        if R.shape[-2:] != (3, 3) or t_world.shape != R.shape[:-1]:
            raise DeformError(
                f"R must be [*T, P, 3, 3] and t_world [*T, P, 3], got {tuple(R.shape)} and "
                f"{tuple(t_world.shape)}"
            )
        if node_positions.shape != R.shape[-3:-1]:
            raise DeformError(
                f"node_positions must have shape {tuple(R.shape[-3:-1])}, "
                f"got {tuple(node_positions.shape)}"
            )
        p = node_positions.to(R)
        t = (R @ p[..., None])[..., 0] + t_world - p
        lead = R.shape[:-2]
        e = eta if isinstance(eta, Tensor) else torch.full(lead, float(eta), dtype=R.dtype)
        return cls(
            quat_wxyz=matrix_to_quat(R),
            S=torch.eye(3, dtype=R.dtype, device=R.device).expand(*lead, 3, 3).clone(),
            t=t,
            eta=e.to(R).expand(lead).clone(),
        )

    def with_eta(self, eta: float | Tensor) -> NodeTransforms:
        """The same transforms with η replaced (a constant or a tensor of eta's shape)."""
        e = eta if isinstance(eta, Tensor) else torch.full_like(self.eta, float(eta))
        return NodeTransforms(self.quat_wxyz, self.S, self.t, e.to(self.eta).expand_as(self.eta))
