"""The runner: manifests written last, skip when up to date, resume from checkpoints,
ignore foreign checkpoints, clear errors for missing or unavailable stages.

Toy stages stand in for preprocess/coarse (monkeypatched into STAGE_FUNCS): each counts
``preprocess.n_frames`` steps, checkpointing every ``checkpoint_every`` steps, and writes
the sum of its RNG draws, so a resumed run must restore RNG state to match a straight one.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline import runner
from pipeline.config import preset
from pipeline.runner import (
    CollectingSink,
    Progress,
    StageContext,
    StageInterrupted,
    TerminalSink,
    read_manifest,
    run_pipeline,
    run_stage,
)
from pipeline.runner.core import StageSpec
from pipeline.runner.sinks import format_bar, format_eta
from pipeline.stages.context import restore_rng_state, rng_state
from pipeline.stages.errors import MissingStageOutput, StageUnavailable

CALLS: list[tuple[str, int]] = []


@dataclass(frozen=True)
class ToyA:
    input_path: Path


@dataclass(frozen=True)
class ToyB:
    preprocess: float


def _counting_stage(config, ctx: StageContext, total: int, seed_extra: float) -> float:
    rng = np.random.default_rng(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    acc, start = 0.0, 0
    state = ctx.load_checkpoint()
    if state is not None:
        acc, start = float(state["acc"]), int(state["step"])
        restore_rng_state(state["rng"], rng, gen)
    CALLS.append((ctx.stage, start))
    for step in range(start, total):
        if ctx.should_stop():
            ctx.save_checkpoint({"step": step, "acc": acc, "rng": rng_state(rng, gen)})
            raise StageInterrupted(ctx.stage, step)
        acc += float(rng.random()) + float(torch.rand(1, generator=gen)) + seed_extra
        if (step + 1) % config.checkpoint_every == 0:
            ctx.save_checkpoint({"step": step + 1, "acc": acc, "rng": rng_state(rng, gen)})
        ctx.report(step + 1, total, {"acc": acc})
    (ctx.stage_dir / "value.json").write_text(json.dumps(acc))
    return acc


def toy_a_run(config, ctx, inputs: ToyA) -> float:
    extra = len(inputs.input_path.read_bytes()) * 1e-3
    return _counting_stage(config, ctx, config.preprocess.n_frames, extra)


def toy_b_run(config, ctx, inputs: ToyB) -> float:
    return _counting_stage(config, ctx, config.coarse.grid // 8, inputs.preprocess)


def toy_load(stage_dir: Path) -> float:
    return float(json.loads((Path(stage_dir) / "value.json").read_text()))


@pytest.fixture
def toy(monkeypatch, tmp_path):
    funcs = {
        "preprocess": StageSpec("preprocess", toy_a_run, toy_load, ToyA),
        "coarse": StageSpec("coarse", toy_b_run, toy_load, ToyB),
    }
    monkeypatch.setattr(runner.core, "STAGE_FUNCS", funcs)
    CALLS.clear()
    src = tmp_path / "clip.mp4"
    src.write_bytes(b"frames" * 10)
    return src, tmp_path / "job"


def _cfg(*over):
    return preset().with_overrides(["preprocess.n_frames=10", "checkpoint_every=3", *over])


class StopAfter:
    def __init__(self, n):
        self.n, self.calls = n, 0

    def __call__(self):
        self.calls += 1
        return self.calls > self.n


def test_runs_then_skips(toy):
    src, job = toy
    sink = CollectingSink()
    run_pipeline(src, job, _cfg(), until="coarse", sink=sink)
    assert (job / "input" / "clip.mp4").read_bytes() == src.read_bytes()
    assert json.loads((job / "config.json").read_text())["preprocess"]["n_frames"] == 10
    m = read_manifest(job / "preprocess")
    assert m["stage"] == "preprocess" and m["config_hash"] == _cfg().stage_hash("preprocess")
    assert set(m["input_hashes"]) == {"input"} and m["code_version"] == runner.code_version()
    assert set(m["artifacts"]) == {"value.json"}
    assert set(read_manifest(job / "coarse")["input_hashes"]) == {"preprocess"}
    assert not (job / "preprocess" / "checkpoint.pt").exists()  # removed when done
    assert [s for s, skipped, _ in sink.finished if not skipped] == ["preprocess", "coarse"]
    assert sink.reports[-1].step == sink.reports[-1].total == 10

    before = {s: (job / s / "manifest.json").read_bytes() for s in ("preprocess", "coarse")}
    sink2 = CollectingSink()
    CALLS.clear()
    run_pipeline(src, job, _cfg(), until="coarse", sink=sink2)
    assert CALLS == [] and [f[1] for f in sink2.finished] == [True, True]
    assert ("preprocess", "skipped: outputs are up to date") in sink2.messages
    assert before == {s: (job / s / "manifest.json").read_bytes() for s in before}


def test_config_change_reruns_that_stage_and_later_ones(toy):
    src, job = toy
    run_pipeline(src, job, _cfg(), until="coarse")
    CALLS.clear()
    run_pipeline(src, job, _cfg("coarse.grid=40"), until="coarse")
    assert [c[0] for c in CALLS] == ["coarse"]
    CALLS.clear()
    run_pipeline(src, job, _cfg("preprocess.n_frames=7", "coarse.grid=40"), until="coarse")
    assert [c[0] for c in CALLS] == ["preprocess", "coarse"]  # coarse's input hash changed


def test_new_input_replaces_the_old_and_reruns(toy, tmp_path):
    src, job = toy
    run_pipeline(src, job, _cfg(), until="preprocess")
    other = tmp_path / "other.mov"
    other.write_bytes(b"different")
    CALLS.clear()
    run_pipeline(other, job, _cfg(), until="preprocess")
    assert [p.name for p in (job / "input").iterdir()] == ["other.mov"]
    assert CALLS == [("preprocess", 0)]
    CALLS.clear()
    run_pipeline(None, job, _cfg(), until="preprocess")  # continue with the stored input
    assert CALLS == []


def test_interrupt_checkpoints_and_resume_matches_a_straight_run(toy, tmp_path):
    src, job = toy
    stop = StopAfter(7)
    with pytest.raises(StageInterrupted) as e:
        run_pipeline(src, job, _cfg(), until="preprocess", should_stop=stop)
    assert e.value.step == 7 and e.value.stage == "preprocess"
    assert (job / "preprocess" / "checkpoint.pt").exists()
    assert read_manifest(job / "preprocess") is None  # not done: no manifest
    assert not list((job / "preprocess").glob("*.partial*"))  # atomic writes leave no partial
    sink = CollectingSink()
    run_pipeline(src, job, _cfg(), until="preprocess", sink=sink)
    assert sink.started == [("preprocess", 7)]
    assert ("preprocess", "resumed from step 7") in sink.messages
    resumed = toy_load(job / "preprocess")

    straight_job = tmp_path / "straight"
    run_pipeline(src, straight_job, _cfg(), until="preprocess")
    assert resumed == toy_load(straight_job / "preprocess")  # RNG state restored exactly


def test_killed_run_resumes_from_the_last_periodic_checkpoint(toy):
    src, job = toy

    class Boom(RuntimeError):
        pass

    def crash_after(n):
        c = StopAfter(n)

        def f():
            if c():
                raise Boom  # like a SIGKILL: no final checkpoint
            return False

        return f

    with pytest.raises(Boom):
        run_pipeline(src, job, _cfg(), until="preprocess", should_stop=crash_after(8))
    sink = CollectingSink()
    run_pipeline(src, job, _cfg(), until="preprocess", sink=sink)
    assert sink.started == [("preprocess", 6)]  # checkpoints at 3 and 6


def test_checkpoint_from_another_config_is_ignored(toy):
    src, job = toy
    with pytest.raises(StageInterrupted):
        run_pipeline(src, job, _cfg(), until="preprocess", should_stop=StopAfter(4))
    sink = CollectingSink()
    run_pipeline(src, job, _cfg("preprocess.n_frames=9"), until="preprocess", sink=sink)
    assert sink.started == [("preprocess", 0)]
    assert any("different configuration" in m for _, m in sink.messages)


def test_tampered_artifact_reruns(toy):
    src, job = toy
    run_pipeline(src, job, _cfg(), until="preprocess")
    (job / "preprocess" / "value.json").write_text("123.0")
    CALLS.clear()
    run_pipeline(src, job, _cfg(), until="preprocess")
    assert CALLS == [("preprocess", 0)]


def test_missing_and_stale_dependencies(toy):
    src, job = toy
    runner.import_input(src, job)
    with pytest.raises(MissingStageOutput, match="has not finished") as e:
        run_stage(job, "coarse", _cfg())
    assert e.value.code == "missing_stage_output"
    run_stage(job, "preprocess", _cfg())
    with pytest.raises(MissingStageOutput, match="different configuration"):
        run_stage(job, "coarse", _cfg("preprocess.n_frames=4"))


def test_unavailable_stages(toy):
    src, job = toy
    with pytest.raises(StageUnavailable) as e:
        run_pipeline(src, job, _cfg(), until="refine")
    assert e.value.code == "stage_unavailable" and "refine" in str(e.value)
    sink = CollectingSink()
    run_pipeline(src, job, _cfg(), until=None, sink=sink)  # runs what exists, then stops
    assert ("refine", "stage 'refine' is not available in this build; stopping before it") in (
        sink.messages
    )
    with pytest.raises(ValueError, match="stage must be one of"):
        run_stage(job, "bogus", _cfg())


def test_registry_has_the_built_stages():
    from pipeline.stages import coarse, preprocess, refine

    funcs = runner.STAGE_FUNCS
    assert funcs["preprocess"].run is preprocess.run and funcs["preprocess"].needs_input
    assert funcs["coarse"].depends == ("preprocess",)
    assert (
        funcs["refine"].depends == ("preprocess", "coarse") and funcs["refine"].load is refine.load
    )
    assert coarse.load is funcs["coarse"].load


def test_context_report_rate_limit_and_eta(tmp_path, monkeypatch):
    sink = CollectingSink()
    ctx = StageContext("refine", tmp_path / "r", sink, report_interval_s=3600)
    t = [100.0]
    monkeypatch.setattr("pipeline.stages.context.time.monotonic", lambda: t[0])
    ctx.report(0, 10, {"a": 1})  # first report goes out
    t[0] = 102.0
    ctx.report(2, 10, {"a": 2})  # rate-limited
    ctx.report(4, 10, {"a": 3}, force=True)
    t[0] = 104.0
    ctx.report(10, 10, {"a": 4})  # last step always goes out
    assert [p.step for p in sink.reports] == [0, 4, 10]
    assert sink.reports[1].eta_s == pytest.approx(2.0 / 4 * 6)
    assert sink.reports[2].eta_s == pytest.approx(0.0)


def test_checkpoint_is_atomic_and_typed(tmp_path):
    ctx = StageContext("x", tmp_path / "x", fingerprint={"k": 1})
    ctx.save_checkpoint({"step": 3, "t": torch.arange(4)})
    again = StageContext("x", tmp_path / "x", fingerprint={"k": 1})
    state = again.load_checkpoint()
    assert state["step"] == 3 and torch.equal(state["t"], torch.arange(4))
    assert again.resumed_from_step == 3
    assert [p.name for p in (tmp_path / "x").iterdir()] == ["checkpoint.pt"]
    with pytest.raises(TypeError, match="dict"):
        ctx.save_checkpoint([1, 2])
    (tmp_path / "x" / "checkpoint.pt").write_bytes(b"garbage")
    sink = CollectingSink()
    assert StageContext("x", tmp_path / "x", sink, fingerprint={"k": 1}).load_checkpoint() is None
    assert "unreadable checkpoint" in sink.messages[0][1]


def test_rng_state_round_trip():
    rng = np.random.default_rng(3)
    gen = torch.Generator().manual_seed(5)
    torch.manual_seed(1)
    np.random.seed(2)
    s = rng_state(rng, gen)
    a = (rng.random(3), torch.rand(2, generator=gen), torch.rand(2), np.random.rand(2))
    restore_rng_state(s, rng, gen)
    b = (rng.random(3), torch.rand(2, generator=gen), torch.rand(2), np.random.rand(2))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_terminal_sink_lines():
    buf = io.StringIO()
    sink = TerminalSink(buf, line_interval_s=0.0)
    sink.stage_started("refine", 40)
    sink.progress(Progress("refine", 50, 200, {"loss": 0.01234}, eta_s=75.0))
    sink.stage_finished("refine", False, 12.34)
    sink.stage_finished("coarse", True, 0.0)
    sink.log("coarse", "hello")
    lines = buf.getvalue().splitlines()
    assert lines[0] == "[refine] started (resumed from step 40)"
    assert lines[1] == "[refine] |######..................|  50/200  25% loss=0.0123 ETA 01:15"
    assert lines[2:] == [
        "[refine] done in 12.3 s",
        "[coarse] skipped (up to date)",
        "[coarse] hello",
    ]
    assert format_eta(None) == "--:--" and format_eta(3725) == "1:02:05"
    assert format_bar(Progress("p", 0, 0, {})).startswith("[p] |####")


@pytest.mark.parametrize(
    ("error", "code"),
    [
        ("pipeline.export.errors:ExportError", "export_failed"),
        ("pipeline.render.types:RenderError", "render_failed"),
        ("pipeline.tracking.errors:TrackingError", "tracks_failed"),
    ],
)
def test_a_layer_error_inside_a_stage_becomes_a_coded_pipeline_error(toy, monkeypatch, error, code):
    import importlib

    from pipeline.runner import PipelineError
    from pipeline.stages.errors import StageFailed

    mod, name = error.split(":")
    exc_type = getattr(importlib.import_module(mod), name)

    def failing(config, ctx, inputs):
        raise exc_type("frames[3] has NaN or infinite values")

    monkeypatch.setitem(
        runner.core.STAGE_FUNCS, "preprocess", StageSpec("preprocess", failing, toy_load, ToyA)
    )
    src, job = toy
    runner.import_input(src, job)
    with pytest.raises(StageFailed) as e:
        run_stage(job, "preprocess", _cfg())
    assert isinstance(e.value, PipelineError) and isinstance(e.value.__cause__, exc_type)
    assert e.value.code == code and e.value.stage == "preprocess"
    assert e.value.message == "preprocess: frames[3] has NaN or infinite values"
    assert not (job / "preprocess" / "manifest.json").exists()


def test_other_errors_inside_a_stage_pass_through_for_a_retry(toy, monkeypatch):
    def flaky(config, ctx, inputs):
        raise OSError(28, "No space left on device")

    monkeypatch.setitem(
        runner.core.STAGE_FUNCS, "preprocess", StageSpec("preprocess", flaky, toy_load, ToyA)
    )
    src, job = toy
    runner.import_input(src, job)
    with pytest.raises(OSError, match="No space left"):
        run_stage(job, "preprocess", _cfg())
