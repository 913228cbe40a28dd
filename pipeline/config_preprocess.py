"""The ``preprocess`` section of the pipeline configuration, and the base of every section.

``_Section`` is the base of the per-stage section models: frozen, unknown keys forbidden.
:class:`PreprocessConfig` holds the input's decoding limits, the mask source and its
box/point prompt (parsed from ``--set`` strings by its validators), and the crop. The
other sections, the whole job configuration and the presets are in :mod:`pipeline.config`,
which re-exports these names. Like it, this module imports nothing of ours.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator


def _whole(x: Any, what: str) -> int:
    """A whole pixel coordinate from an int, a float with no fraction or a string."""
    try:
        f = float(x)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} coordinates are whole pixels, got {x!r}") from exc
    if f != int(f):
        raise ValueError(f"{what} coordinates are whole pixels, got {x!r}")
    return int(f)


class _Section(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class PreprocessConfig(_Section):
    """Decoding, masking, cropping and resizing of the input video."""

    n_frames: int = Field(16, ge=1, le=512, description="frames sampled evenly from the video")
    resolution: int = Field(256, ge=32, le=2048, description="working resolution (square)")
    mask: Literal["auto", "alpha", "prompt", "matting", "background", "temporal"] = Field(
        "auto",
        description="mask source: auto = alpha if the input has one, else the box/point prompt "
        "if given, else the matting model if set, else the uniform border colour if the border "
        "is uniform, else the temporal background model if the camera is still, else the job "
        "fails with needs_prompt. background = uniform border colour; temporal = per-pixel "
        "median background of a still camera",
    )
    box: tuple[int, int, int, int] | None = Field(
        None,
        description="prompt box 'x0,y0,x1,y1' (source pixels, ends exclusive) around the object "
        "on sampled frame prompt_frame; GrabCut + optical-flow propagation make the masks",
    )
    fg_points: tuple[tuple[int, int], ...] = Field(
        (), description="prompt points on the object, 'x,y;x,y' (source pixels)"
    )
    bg_points: tuple[tuple[int, int], ...] = Field(
        (), description="prompt points on the background, 'x,y;x,y' (source pixels)"
    )
    prompt_frame: int = Field(0, ge=0, description="sampled frame the prompt is drawn on")
    prompt_background: bool = Field(
        True,
        description="background evidence for the prompt's GrabCut: with a still camera the "
        "temporal model's object pixels are sure object (keeps parts coloured like the "
        "background); with a moving camera whose background homographies explain, the "
        "aligned model's background pixels are never sure object, and the prompt frame gets "
        "motion seeds",
    )
    prompt_motion: bool = Field(
        False,
        description="seed the prompt frame's mask with pixels that move against the "
        "background even where the aligned background model does not hold (where it holds "
        "they are on anyway; a shaking real camera fools them)",
    )
    still_px: float = Field(
        0.3,
        gt=0,
        le=50,
        description="camera counts as still when the median flow between sampled frames is "
        "below this (px at a 256-px short side; still clips measure <= 0.06, panning ones "
        ">= 0.56); only then does auto use the temporal model",
    )
    bg_threshold: float = Field(
        0.1, gt=0, le=1.5, description="min RGB distance (0-1 units) from the border colour"
    )
    grabcut: bool = Field(False, description="refine background masks with OpenCV GrabCut")
    matting_model_path: str | None = Field(
        None, description="local TorchScript/ONNX matting model (image -> alpha); never fetched"
    )
    object_radius: float = Field(
        0.5, gt=0, le=1.5, description="world radius the object's half-extent is scaled to"
    )

    @field_validator("box", mode="before")
    @classmethod
    def _parse_box(cls, v: Any) -> Any:
        if isinstance(v, str):
            if v.strip().lower() in ("", "none", "null"):
                return None
            parts = [p for p in v.replace(" ", ",").split(",") if p]
            if len(parts) != 4:
                raise ValueError(f"a box is four integers 'x0,y0,x1,y1', got {v!r}")
            v = parts
        if v is not None:
            v = tuple(_whole(p, "box") for p in v)
            if len(v) == 4 and not (v[2] > v[0] and v[3] > v[1]):
                raise ValueError(f"box {v} is empty: need x1 > x0 and y1 > y0")
        return v

    @field_validator("fg_points", "bg_points", mode="before")
    @classmethod
    def _parse_points(cls, v: Any) -> Any:
        if v is None:
            return ()
        if isinstance(v, str):
            v = [p.split(",") for p in v.split(";") if p.strip()]
        out = []
        for p in v:
            if isinstance(p, str) or len(p) != 2:
                raise ValueError(f"a point is 'x,y', got {p!r}")
            out.append((_whole(p[0], "point"), _whole(p[1], "point")))
        return tuple(out)

    folder_fps: float = Field(24.0, gt=0, le=1000, description="fps of image-sequence inputs")
    max_input_frames: int = Field(20_000, ge=1, description="reject inputs with more frames")
    max_seconds: float = Field(900.0, gt=0, description="reject videos longer than this")
    max_side: int = Field(8192, ge=32, description="reject frames wider or taller than this")
    max_file_mb: float = Field(2048.0, gt=0, description="reject input files bigger than this")
