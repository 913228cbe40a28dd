"""dm4d pipeline: the video-to-4D algorithm (DreamMesh4D), free of HTTP, Redis and RQ.

Import direction inside this package (checked by import-linter, see pyproject.toml)::

    structures | conventions -> geometry -> render | deform | synthetic
        -> losses | guidance | export -> stages -> runner -> cli

A module may import from its own layer's siblings only through lower layers; higher
layers are never imported from lower ones.
"""
