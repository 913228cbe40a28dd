"""The tracking package's root exception."""

from __future__ import annotations


class TrackingError(ValueError):
    """A tracking input (frames, masks, seeds, parameters) is malformed."""
