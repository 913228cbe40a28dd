"""What a create request becomes before it is a job: its options checked against this
server's settings, its prompt against the probed frame, its stages, the probe's limits for
its preset, the owner's disk quota, and the upload placed as the job's input
(``service.jobs_api`` routes the request)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from fastapi.concurrency import run_in_threadpool
from pydantic import ValidationError

from api_schema import JobOptions
from api_schema.errors import ErrorCode
from api_schema.jobs import model_registry_names, suggest_option
from service import queueing
from service.blobs import owner_bytes
from service.disk import Quota, private_dir
from service.errors import ApiError
from service.probe import ProbeLimits, ProbeResult, unpack_frames
from service.state import AppState


def parse_options(raw: str | None, st: AppState) -> JobOptions:
    try:
        opts = JobOptions.model_validate_json(raw) if raw and raw.strip() else JobOptions()
    except ValidationError as exc:
        errors = [_option_error(e) for e in exc.errors()]
        raise ApiError(
            ErrorCode.invalid_options, "the job options are invalid", {"errors": errors}
        ) from None
    s = st.settings
    if opts.n_frames is not None and opts.n_frames > s.max_frames:
        raise ApiError(
            ErrorCode.invalid_options,
            f"n_frames must be at most {s.max_frames} on this server",
            {"errors": [{"loc": ["n_frames"], "msg": f"at most {s.max_frames}", "type": "limit"}]},
        )
    if opts.matting_model is not None and opts.matting_model not in model_registry_names(
        s.matting_models
    ):
        raise ApiError(
            ErrorCode.invalid_options,
            f"matting_model {opts.matting_model!r} is not registered on this server",
            {"errors": [{"loc": ["matting_model"], "msg": "unknown model", "type": "value_error"}]},
        )
    opts = check_guidance(opts, s.model_names)
    if opts.until is not None and opts.until not in s.stages:
        raise ApiError(
            ErrorCode.invalid_options,
            f"until={opts.until!r} is not a stage this server runs ({s.stages})",
            {"errors": [{"loc": ["until"], "msg": "unknown stage", "type": "value_error"}]},
        )
    return opts


def check_guidance(opts: JobOptions, names: list[str]) -> JobOptions:
    """Guidance options against the registered model ``names`` (``DM4D_MODELS``): guidance
    on a server without a model is 422 ``guidance_unavailable``, an unknown name (or a model
    for a job that asks no stage for guidance) ``invalid_options``. A guided job without a
    ``guidance_model`` gets the first registered one (so its record says which ran)."""
    guided = opts.guided_stages()
    if not guided and opts.guidance_model is None:
        return opts
    if not names:
        raise ApiError(
            ErrorCode.guidance_unavailable,
            "diffusion guidance (zero123) needs a guidance model and this server has none "
            "registered (the operator sets DM4D_MODELS=name=/path/to/model-folder)",
            {"stages": guided, "registered": []},
        )
    if opts.guidance_model is not None and opts.guidance_model not in names:
        raise ApiError(
            ErrorCode.invalid_options,
            f"guidance_model {opts.guidance_model!r} is not registered on this server; "
            f"registered: {', '.join(names)}",
            {
                "errors": [
                    {"loc": ["guidance_model"], "msg": "unknown model", "type": "value_error"}
                ],
                "registered": names,
            },
        )
    if not guided:
        raise ApiError(
            ErrorCode.invalid_options,
            "guidance_model is only used with refine.guidance or dynamic.guidance = 'zero123'",
            {
                "errors": [
                    {"loc": ["guidance_model"], "msg": "no guided stage", "type": "value_error"}
                ]
            },
        )
    if opts.guidance_model is None:
        opts = opts.model_copy(update={"guidance_model": names[0]})
    return opts


def _option_error(e: Any) -> dict[str, Any]:
    """A validation error of the options; an unknown key gets a "did you mean"."""
    out = {"loc": list(e["loc"]), "msg": e["msg"], "type": e["type"]}
    if e["type"] == "extra_forbidden" and e["loc"] and isinstance(e["loc"][0], str):
        hint = suggest_option(e["loc"][0])
        if hint:
            out["msg"] = f"unknown option; did you mean {hint!r}?"
            out["suggestion"] = hint
    return out


def check_prompt(opts: JobOptions, width: int | None, height: int | None) -> None:
    """A prompt box or point must lie inside the probed frame size (422 otherwise)."""
    if width is None or height is None:
        return
    bad: list[dict] = []
    if opts.box is not None:
        x0, y0, x1, y1 = opts.box
        if not (x1 > x0 and y1 > y0):
            bad.append({"loc": ["box"], "msg": "empty: need x1 > x0 and y1 > y0"})
        elif x1 > width or y1 > height:
            bad.append({"loc": ["box"], "msg": f"outside the {width}x{height} frame"})
    for name in ("fg_points", "bg_points"):
        for i, (x, y) in enumerate(getattr(opts, name) or []):
            if x >= width or y >= height:
                bad.append({"loc": [name, i], "msg": f"outside the {width}x{height} frame"})
    if bad:
        raise ApiError(
            ErrorCode.prompt_outside_frame,
            f"the prompt does not lie inside the {width}x{height} video frame "
            "(source pixels, x0,y0 inclusive, x1,y1 exclusive)",
            {"errors": bad, "width": width, "height": height},
        )


async def check_capable_worker(st: AppState, opts: JobOptions) -> None:
    """With ``require_gpu_worker``: 503 for a job that needs a GPU while no worker serves
    the gpu queue, or a guidance model while no worker holding it serves its queue (without
    it such a job waits there until one comes)."""
    s = st.settings
    if not s.require_gpu_worker:
        return
    stages = stages_for(opts, st)
    models = opts.stage_models()
    gpu = [x for x in stages if s.capability(opts.preset, x) == "gpu" and x not in models]
    if gpu and await run_in_threadpool(queueing.serving_workers, st.rq, s, "gpu") == 0:
        raise ApiError(
            ErrorCode.no_capable_worker,
            f"the {opts.preset!r} preset needs a GPU worker and none is running; try later "
            "or use the 'preview' preset",
            {"capability": "gpu", "stages": gpu},
        )
    guided = [x for x in stages if x in models]
    if guided and opts.guidance_model is not None:
        model = opts.guidance_model
        if await run_in_threadpool(queueing.serving_workers, st.rq, s, "gpu", model) == 0:
            raise ApiError(
                ErrorCode.no_capable_worker,
                f"guidance model {model!r} needs a GPU worker that holds it (DM4D_MODELS on "
                "the worker) and none is running; try later or leave guidance off",
                {"capability": "gpu", "model": model, "stages": guided},
            )


def stages_for(opts: JobOptions, st: AppState) -> list[str]:
    stages = list(st.settings.stages)
    if opts.until is not None:
        stages = stages[: stages.index(opts.until) + 1]
    return stages


def probe_limits(st: AppState, preset: str, upload_bytes: int) -> ProbeLimits:
    s = st.settings
    frames, seconds, pixels = s.input_limits(preset)
    return ProbeLimits(
        preset=preset,
        max_frames=frames,
        max_seconds=seconds,
        max_pixels=pixels,
        max_unpacked_bytes=min(s.max_unpacked_bytes, int(s.max_unpack_ratio * upload_bytes)),
        max_members=s.max_archive_members,
        pil_max_pixels=max(s.max_input_pixels_preview, s.max_input_pixels_paper),
    )


async def owner_quota(st: AppState, owner: str) -> Quota:
    """The owner's disk quota and what all its job folders (every state) and the uploads
    this process is receiving for it hold now."""
    ids = set(await st.store.owner_job_ids(owner)) | st.uploads.get(owner, set())
    used = await run_in_threadpool(owner_bytes, st, ids)
    return Quota(st.settings.max_disk_bytes_per_key, used)


def place_input(
    job_dir: Path,
    upload_path: Path,
    filename: str,
    probe: ProbeResult,
    limits: ProbeLimits,
    quota: Quota,
) -> None:
    inp = private_dir(job_dir / "input")
    if probe.kind == "frames":
        unpack_frames(upload_path, inp / "frames", limits, quota)
        upload_path.unlink()
    else:
        os.replace(upload_path, inp / filename)
