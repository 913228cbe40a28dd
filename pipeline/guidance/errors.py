"""The guidance package's exceptions (library layer: plain ``ValueError`` subclasses; the
stages turn :class:`GuidanceModelError` into ``GuidanceUnavailable``)."""

from __future__ import annotations


class GuidanceError(ValueError):
    """A guidance call was given inputs of the wrong type, shape or value."""


class GuidanceModelError(GuidanceError):
    """The model folder is not set, missing, incomplete or malformed, or the optional
    packages (diffusers, transformers) are not installed. The message names what is wrong."""
