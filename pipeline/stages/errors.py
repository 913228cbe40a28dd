"""The pipeline's root exception and one subclass per kind of failure a user can cause.

Every error carries a machine-readable ``code`` (stable strings the worker copies into the
job record and the CLI prints), so callers branch on ``err.code``, never on message text.
The CLI turns any :class:`PipelineError` into one line on stderr and exit code 2.
"""

from __future__ import annotations


class PipelineError(Exception):
    """Root of the errors a job can fail with (bad input, missing capability, ...)."""

    code: str = "pipeline_error"

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message

    def __str__(self) -> str:
        return f"{self.code}: {self.message}"


class UnsupportedFormat(PipelineError):
    """The input is not a video, an image folder or a zip of images we can read."""

    code = "unsupported_format"


class UnreadableInput(PipelineError):
    """The input exists but cannot be decoded (corrupt, truncated, wrong extension)."""

    code = "unreadable_input"


class EmptyInput(PipelineError):
    """The input holds no frames (empty file, empty folder, zip without images)."""

    code = "empty_input"


class NoForeground(PipelineError):
    """No object could be separated from the background."""

    code = "no_foreground"


class NeedsPrompt(PipelineError):
    """The camera moves and nothing else separates the object: a box prompt is needed."""

    code = "needs_prompt"


class PromptOutsideFrame(PipelineError):
    """The box or points of ``preprocess.box`` / ``fg_points`` / ``bg_points`` do not lie
    inside the frame (or the prompt frame is not a sampled frame)."""

    code = "prompt_outside_frame"


class TooManyFrames(PipelineError):
    """The input has more frames than ``preprocess.max_input_frames`` allows."""

    code = "too_many_frames"


class TooLong(PipelineError):
    """The video lasts longer than ``preprocess.max_seconds``."""

    code = "too_long"


class TooLarge(PipelineError):
    """The file or its frames exceed ``preprocess.max_file_mb`` / ``preprocess.max_side``."""

    code = "too_large"


class MattingUnavailable(PipelineError):
    """``preprocess.matting_model_path`` is set but the model cannot be used."""

    code = "matting_unavailable"


class BadMeshFile(PipelineError):
    """``coarse.mesh_path`` is missing, unreadable or holds no usable triangles."""

    code = "bad_mesh"


class CoarseMeshFailed(PipelineError):
    """The coarse mesh could not be built from the silhouette."""

    code = "coarse_failed"


class GuidanceUnavailable(PipelineError):
    """A diffusion guidance model was requested but is not available in this build."""

    code = "guidance_unavailable"


class DeviceUnavailable(PipelineError):
    """The configured device (e.g. ``cuda``) is not available on this machine."""

    code = "device_unavailable"


class DynamicStageError(PipelineError):
    """The dynamic stage cannot run on its inputs (e.g. a mesh too small for a graph, tracks
    of another video)."""

    code = "dynamic_failed"


class StageUnavailable(PipelineError):
    """A stage was requested that this build does not implement yet."""

    code = "stage_unavailable"


class MissingStageOutput(PipelineError):
    """A stage needs the output of an earlier stage that has not finished."""

    code = "missing_stage_output"


class BadJobFolder(PipelineError):
    """The job folder or its input is not what the runner expects."""

    code = "bad_job_folder"


class StageFailed(PipelineError):
    """A stage's computation rejected its own data: a library layer raised its ValueError
    (``ExportError``, ``RenderError``, ...; bad shapes, NaN, an unencodable frame). Given the
    same inputs a retry fails the same way, so the worker fails the job at once; ``code``
    names the layer (``export_failed``, ``render_failed``, ...)."""

    code = "stage_failed"

    def __init__(self, stage: str, message: str, code: str | None = None) -> None:
        super().__init__(f"{stage}: {message}")
        self.stage = stage
        if code is not None:
            self.code = code
