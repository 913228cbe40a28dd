"""Training losses of the refine and dynamic stages (pure functions of tensors).

Owns: ARAP with sparse rest-pose cotangent weights and the skinning rotations (``arap``);
mesh regularisers such as normal consistency and Laplacian smoothing (``mesh_reg``); image
losses on renders: reference RGB and mask (``image``). Each module says how its energy
is normalised so that loss weights need not change with the mesh resolution. Root
exception: ``LossError`` (a ``ValueError``).

Imports ``pipeline.deform``, ``pipeline.render``, ``pipeline.geometry``,
``pipeline.structures`` and ``pipeline.conventions`` only; stages import this package.
"""

from pipeline.losses.arap import ArapWeights, arap_energy, arap_energy_dense, arap_weights
from pipeline.losses.errors import LossError

__all__ = ["ArapWeights", "LossError", "arap_energy", "arap_energy_dense", "arap_weights"]
