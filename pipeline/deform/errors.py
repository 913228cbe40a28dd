"""The deform package's root exception."""

from __future__ import annotations


class DeformError(ValueError):
    """A deformation input (graph, node transforms, mesh, config) is malformed."""
