"""The root exception of ``pipeline.synthetic``."""

from __future__ import annotations


class SyntheticError(ValueError):
    """A synthetic-scene, rasterizer or dataset call got an argument it cannot use."""
