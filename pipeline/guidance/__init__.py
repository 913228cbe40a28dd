"""Diffusion guidance (SDS) for unseen views: pluggable, off by default.

``none`` (default) needs no weights. Zero123-family SDS through diffusers, loaded from a
local folder the user configures, is planned; no code path downloads weights. This package
sits beside ``losses`` and ``export`` and imports only lower layers.
"""
