"""The contract models and the Redis record codec."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from datetime import UTC, datetime

import pytest
from pydantic import ValidationError

from api_schema import (
    ArtifactEvent,
    ArtifactPublic,
    ErrorBody,
    EventAdapter,
    InputInfo,
    JobOptions,
    JobState,
    LogEvent,
    ProgressEvent,
    RetryingEvent,
    StageFinishedEvent,
    StageStartedEvent,
    StatusEvent,
)
from api_schema.store import (
    JobRecord,
    decode_event,
    encode_event,
    is_job_id,
    is_stream_id,
    new_job_id,
    stream_id_after,
    transition_argv,
)

T = datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC)


def test_every_event_type_round_trips_through_the_stream_encoding() -> None:
    art = ArtifactPublic(
        name="export/result.usdc",
        stage="export",
        size_bytes=5,
        media_type="application/octet-stream",
        url="/x",
    )
    samples = [
        StatusEvent(
            job_id="j",
            time=T,
            state=JobState.failed,
            stage="refine",
            progress=0.5,
            error=ErrorBody(code="stage_failed", message="m", detail={"k": 1}),
        ),
        StageStartedEvent(job_id="j", time=T, stage="coarse", attempt=2, resumed_from_step=40),
        StageFinishedEvent(job_id="j", time=T, stage="coarse", skipped=True, seconds=0.0),
        ProgressEvent(
            job_id="j",
            time=T,
            stage="refine",
            step=3,
            total=9,
            progress=0.4,
            losses={"rgb": 0.25},
            eta_s=1.5,
        ),
        ArtifactEvent(job_id="j", time=T, artifact=art),
        RetryingEvent(
            job_id="j",
            time=T,
            stage="dynamic",
            attempt=2,
            resumed_from_step=None,
            reason="worker_lost",
        ),
        LogEvent(job_id="j", time=T, stage=None, level="warning", message="hello"),
    ]
    for i, ev in enumerate(samples):
        etype, data = encode_event(ev)
        assert etype == ev.type and "id" not in json.loads(data)
        back = decode_event(f"{1000 + i}-0", {"type": etype, "data": data})
        assert type(back) is type(ev) and back.id == f"{1000 + i}-0"
        assert back.model_dump(exclude={"id"}) == ev.model_dump(exclude={"id"})
    with pytest.raises(ValidationError):
        EventAdapter.validate_python({"type": "teleport", "job_id": "j", "time": T.isoformat()})


def test_job_options_bounds_and_unknown_keys() -> None:
    assert JobOptions().preset == "preview"
    for bad in (
        {"n_frames": 0},
        {"n_frames": 513},
        {"resolution": 31},
        {"refine_steps": -1},
        {"batch": "has space"},
        {"until": "paint"},
        {"preset": "fast"},
        {"colour": 1},
        {"n_frames": True},
        {"n_frames": "64"},
        {"seed": 3.0},
        {"box": [1, 2, "3", 4]},
    ):
        with pytest.raises(ValidationError):
            JobOptions.model_validate(bad)
        with pytest.raises(ValidationError):
            JobOptions.model_validate_json(json.dumps(bad))
    opts = JobOptions.model_validate({"n_frames": 512, "until": "refine", "batch": "b-1.x"})
    assert opts.n_frames == 512 and opts.until == "refine"


def test_record_hash_round_trip() -> None:
    rec = JobRecord(
        id=new_job_id(),
        owner="alice",
        stages=["preprocess", "coarse"],
        options=JobOptions(n_frames=4, batch="b"),
        input=InputInfo(filename="a.mp4", size_bytes=3, kind="video", frames=4, width=2, height=2),
        created_at=T,
        updated_at=T,
        error=ErrorBody(code="x", message="y"),
        rq_ids=["r1"],
        cancel_requested=True,
        cancel_requested_at=12.5,
        step=3,
        total=9,
    )
    raw = rec.to_hash()
    assert all(isinstance(v, str) for v in raw.values())
    assert raw["cancel_requested"] == "1" and raw["state"] == "queued"
    assert JobRecord.from_hash(raw) == rec
    # fields written later by other processes (and unknown ones) decode too
    raw.update({"attempt:coarse": "2", "started_at": "", "stage": "coarse"})
    back = JobRecord.from_hash(raw)
    assert back.stage == "coarse" and back.started_at is None and back.batch == "b"


def test_batch_record_hash_roundtrip() -> None:
    from api_schema.batches import BatchItemRecord, BatchRecord, BatchState

    rec = BatchRecord(
        id=new_job_id(),
        owner="alice",
        state=BatchState.running,
        layout="synth",
        vary={"dynamic.skinning": ["lbs", "dqs"]},
        options={"preset": "preview"},
        items=[BatchItemRecord(item="bend", variant={"dynamic.skinning": "lbs"}, job_id="j1")],
        created_at=T,
        cancel_requested=True,
        aggregate={"n": 2},
        error=ErrorBody(code="x", message="y"),
        aggregate_runs=1,
        aggregate_claimed_at=3.25,
    )
    raw = rec.to_hash()
    assert all(isinstance(v, str) for v in raw.values())
    assert raw["state"] == "running" and raw["cancel_requested"] == "1"
    assert raw["finished_at"] == "" and json.loads(raw["vary"]) == {
        "dynamic.skinning": ["lbs", "dqs"]
    }
    assert BatchRecord.from_hash(raw) == rec
    # an empty JSON field reads back as the field's default
    raw.update({"items": "", "report": ""})
    back = BatchRecord.from_hash(raw)
    assert back.items == [] and back.report is None


def test_ids() -> None:
    a = new_job_id(1_700_000_000.0)
    b = new_job_id(1_700_000_000.001)
    assert is_job_id(a) and a[:11] < b[:11] and len(a) == 23
    assert not is_job_id("../etc") and not is_job_id(a.upper())
    ids = [new_job_id() for _ in range(5)]
    time.sleep(0.002)
    assert new_job_id() > max(ids)
    assert stream_id_after("10-1", "10-0") and stream_id_after("11-0", "10-9")
    assert not stream_id_after("10-0", "10-0") and stream_id_after("2-0", "0")
    assert is_stream_id("1700000000000-3") and is_stream_id("0") and not is_stream_id("1-x")
    assert not is_stream_id("$") and not is_stream_id("")
    # Redis's range: two unsigned 64-bit integers, ASCII digits
    assert is_stream_id(f"{2**64 - 1}-{2**64 - 1}") and not is_stream_id(f"{2**64}-0")
    assert not is_stream_id(f"1-{2**64}") and not is_stream_id("\u00b2-0")


def test_transition_argv_layout() -> None:
    ev = LogEvent(job_id="j", time=T, message="m")
    argv = transition_argv(JobState.running, "*", ev, {"stage": "coarse"})
    assert argv[:3] == ["running", "*", "log"] and argv[5:] == ["stage", "coarse"]
    assert transition_argv(None, "any", None)[:4] == ["", "any", "", ""]


def test_prompt_options_from_submit_sets() -> None:
    """`dm4d submit --set box=x0,y0,x1,y1 --set fg_points=x,y;x,y` reach JobOptions as the
    API would parse them (text or JSON arrays); bad prompts are validation errors."""
    from service.cli import parse_sets

    sets = parse_sets(["box=30,12,156,144", "fg_points=92,22;60,120", "bg_points=[[1,2]]"])
    opts = JobOptions.model_validate_json(json.dumps(sets))
    assert opts.box == (30, 12, 156, 144)
    assert opts.fg_points == [(92, 22), (60, 120)] and opts.bg_points == [(1, 2)]
    for bad in ({"box": "30,12,156"}, {"box": [5, 5, 2, 9]}, {"fg_points": "1,2,3"},
                {"box": [-1, 0, 4, 4]}, {"matting_model": "../x"}):  # fmt: skip
        with pytest.raises(ValidationError):
            JobOptions.model_validate_json(json.dumps(bad))


def test_the_service_stage_list_is_the_pipelines():
    from api_schema.jobs import STAGE_NAMES
    from pipeline.config import STAGES

    assert STAGE_NAMES == STAGES


def test_rq_chain_ids_round_trip():
    from api_schema.chain import generation_of, job_id_of, rq_job_id
    from api_schema.store import new_job_id

    jid = new_job_id()
    rid = rq_job_id(jid, 3, "dynamic")
    assert (job_id_of(rid), generation_of(rid)) == (jid, 3)
    for other in ("rq:job:abc", "dm4d-x", "other-abc-g1-coarse", f"dm4d-{jid}-gx-coarse"):
        assert generation_of(other) is None
    assert job_id_of("other-abc-g1-coarse") is None


def test_chain_module_loads_no_redis_client():
    code = "import sys, api_schema.chain; print('rq' in sys.modules, 'redis' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux only")
def test_parent_death_signal_is_set_in_the_kernel() -> None:
    """The one prctl helper both sides use really sets the signal (read back with
    PR_GET_PDEATHSIG, in a child so this test process keeps its own)."""
    code = (
        "import ctypes, signal\n"
        "from api_schema.procs import set_parent_death_signal\n"
        "assert set_parent_death_signal(signal.SIGUSR2) is None\n"
        "out = ctypes.c_int(0)\n"
        "ctypes.CDLL('libc.so.6').prctl(2, ctypes.byref(out), 0, 0, 0)  # PR_GET_PDEATHSIG\n"
        "print(out.value)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert int(res.stdout) == int(signal.SIGUSR2)


def test_pipeline_settings_file_is_current() -> None:
    """api_schema/pipeline_settings.json is what the pipeline config's schema says now."""
    from api_schema.settings import SETTINGS_FILE, pipeline_settings
    from pipeline.config import settings_schema

    assert pipeline_settings() == settings_schema(), f"{SETTINGS_FILE} is stale: run make schema"


def test_job_options_take_types_and_bounds_from_the_settings() -> None:
    """Each mapped option has its setting's JSON type (and enum), and bounds inside its
    setting's: what the service accepts, the pipeline accepts."""
    from pydantic import TypeAdapter

    from api_schema.settings import pipeline_settings, setting_bounds

    def value(schema: dict) -> dict:
        branches = [b for b in schema.get("anyOf", []) if b.get("type") != "null"]
        return branches[0] if len(branches) == 1 else schema

    keys = JobOptions.config_keys()
    assert len(keys) == 14
    for field, key in keys.items():
        mine = value(JobOptions.model_json_schema()["properties"][field])
        theirs = value(pipeline_settings()[key])
        assert mine.get("type") == theirs.get("type"), (field, mine, theirs)
        assert mine.get("enum") == theirs.get("enum"), field
        for k in ("minItems", "maxItems"):
            if k in theirs and field == "box":
                assert mine[k] == theirs[k], field
        lo, hi = setting_bounds(key)
        assert mine.get("minimum", lo) >= lo and mine.get("maximum", hi) <= hi, field
        # the annotation itself validates like the schema says (e.g. a bool is not an int)
        TypeAdapter(JobOptions.model_fields[field].annotation).validate_python(None)
    # bounds come from the settings: the pipeline's 512 frames, the service's 511 prompt frame
    props = JobOptions.model_json_schema()["properties"]
    assert value(props["n_frames"])["maximum"] == setting_bounds("preprocess.n_frames")[1] == 512
    assert value(props["prompt_frame"])["maximum"] == 511
    with pytest.raises(KeyError, match="not a pipeline setting"):
        from api_schema.settings import config_option

        config_option("preprocess.no_such_key")


def test_service_imports_neither_the_pipeline_nor_torch() -> None:
    """Loading the whole service app (with the job options and their settings file) pulls in
    no pipeline module, no torch, no numba, no OpenCV."""
    code = (
        "import sys, service.app, service.cli\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        "{'pipeline', 'worker', 'torch', 'numba', 'cv2'})\n"
        "print(bad)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "[]", res.stdout
