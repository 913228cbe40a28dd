"""The losses package's root exception."""

from __future__ import annotations


class LossError(ValueError):
    """A loss was given inputs of the wrong type, shape or value."""
