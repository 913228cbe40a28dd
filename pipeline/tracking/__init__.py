"""2D point tracks from the video itself: dense optical flow chained into long tracks.

Owns: dense flow between two frames with OpenCV (``flow``: DIS, RLOF, DeepFlow, Farneback)
and the tracker (``tracks``) that seeds points on the reference frame's foreground, chains
consecutive flows with forward-backward checks, corrects drift by matching each frame
directly against the seed frame, flags occlusions, re-seeds where tracks die and gives a
confidence per track and frame. Pure numpy + OpenCV; no torch, no meshes (lifting seeds to
surface points is the tracks stage's job). Root exception: ``TrackingError``.

Import direction: sits in the layer above ``geometry`` beside ``render`` / ``deform`` /
``synthetic``; imports nothing of ours but its own modules.
"""

from pipeline.tracking.errors import TrackingError
from pipeline.tracking.flow import FLOW_METHODS, FlowMethod, dense_flow, sample_bilinear
from pipeline.tracking.tracks import TrackParams, Tracks2D, seed_points, track_points

__all__ = [
    "FLOW_METHODS",
    "FlowMethod",
    "TrackParams",
    "Tracks2D",
    "TrackingError",
    "dense_flow",
    "sample_bilinear",
    "seed_points",
    "track_points",
]
