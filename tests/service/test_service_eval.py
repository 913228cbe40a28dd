"""``dm4d eval`` (service/eval_cli.py): argument parsing, the error paths, and the
acceptance test of issue 17: one command runs a synthetic dataset x a skinning grid
through a real redis-server, real worker processes and the real pipeline (tiny settings)
and downloads the report with the ablation table.

The error paths run the real CLI as a subprocess against a real API (uvicorn in a thread,
``svc_stack.Stack``) and stub-stage workers; the acceptance tests let ``dm4d eval`` start
its embedded service (``dm4d serve``: private redis-server, API, workers, reaper).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import signal
import subprocess
import time
import zipfile
from pathlib import Path

import httpx
import pytest
from svc_stack import ALICE, DM4D, Stack

from service import eval_cli
from service.embedded import free_port

# the smallest settings the real pipeline runs with (seconds per item with a warm numba
# cache; most of an item's time is the workers' per-stage start-up)
TINY = {
    "preprocess.n_frames": 4,
    "preprocess.resolution": 64,
    "refine.steps": 3,
    "dynamic.steps": 3,
    "coarse.gs_steps": 3,
    "coarse.target_faces": 200,
    "evaluate.chamfer_samples": 500,
    "export.preview": False,
    "export.usdz": False,
    "export.glb": False,
}
TRUTH_METRICS = ("chamfer", "normal_consistency", "motion_fidelity", "test_psnr", "test_ssim")


def tiny_sets() -> list[str]:
    out = []
    for k, v in TINY.items():
        out += ["--set", f"{k}={json.dumps(v)}"]
    return out


def run_eval(
    *args: str, timeout: float, env: dict[str, str] | None = None, cwd: Path | None = None
):
    """``dm4d eval ARGS`` as a subprocess of the real CLI."""
    full_env = {**os.environ, **(env or {})}
    for name in ("DM4D_SERVER", "DM4D_API_KEY"):
        if env is None or name not in env:
            full_env.pop(name, None)
    return subprocess.run(
        [*DM4D, "eval", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=full_env,
        cwd=cwd,
    )


def one_line_error(proc: subprocess.CompletedProcess[str]) -> str:
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("dm4d eval: ")]
    assert lines, proc.stderr
    return lines[-1]


# -- arguments ---------------------------------------------------------------------------
def test_vary_keys_and_values_are_parsed_as_set_is() -> None:
    grid = eval_cli.parse_vary(
        ["skinning=lbs,dqs,hybrid", "dynamic.steps=10, 20", "tracks.anchor=true,false"]
    )
    assert grid == {
        "dynamic.skinning": ["lbs", "dqs", "hybrid"],
        "dynamic.steps": [10, 20],
        "tracks.anchor": [True, False],
    }
    # a job option by its name becomes its dotted key, as the server canonicalizes it
    assert eval_cli.parse_vary(["refine_steps=1,2"]) == {"refine.steps": [1, 2]}
    assert eval_cli.parse_vary(["preset=preview"]) == {"preset": ["preview"]}
    # a JSON array for values that hold commas
    assert eval_cli.parse_vary(['preprocess.box=["0,0,8,8","1,1,9,9"]']) == {
        "preprocess.box": ["0,0,8,8", "1,1,9,9"]
    }


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("skinning", "must look like key=v1,v2"),
        ("=lbs", "has no key"),
        ("skinnig=lbs", "did you mean 'dynamic.skinning'"),
        ("steps=1,2", "ambiguous"),
        ("skinning=lbs,lbs", "repeated"),
        ("skinning=lbs,,dqs", "empty value"),
        ("until=export", "cannot be varied"),
        ("preprocess.box=[[0,0,8,8]]", "must be a number, text"),
    ],
)
def test_bad_vary_items_say_why(item: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        eval_cli.parse_vary([item])


def test_vary_twice_is_refused() -> None:
    with pytest.raises(ValueError, match="given twice"):
        eval_cli.parse_vary(["skinning=lbs", "dynamic.skinning=dqs"])


def test_spec_resolves_bare_set_names_and_checks_every_variant() -> None:
    spec = eval_cli.build_spec(["skinning=lbs,dqs"], ["preset=preview", "n_frames=4"], "abl")
    assert spec == {
        "options": {"preset": "preview", "n_frames": 4},
        "vary": {"dynamic.skinning": ["lbs", "dqs"]},
        "name": "abl",
    }
    spec = eval_cli.build_spec([], ["skinning=dqs", "refine.steps=5", "chamfer_samples=100"], None)
    assert spec["options"] == {
        "dynamic.skinning": "dqs",
        "refine.steps": 5,
        "evaluate.chamfer_samples": 100,
    }
    assert spec["vary"] == {}


def _start_eval(
    tmp_path: Path, videos: dict[str, Path], args: list[str], env: dict[str, str] | None = None
) -> tuple[subprocess.Popen[str], str]:
    """``dm4d eval`` on a one-video folder dataset with ``args`` (and ``--timeout 100``),
    started in the background; the process and the batch id from its first line
    ("batch <id>: N items (videos dataset)")."""
    ds = tmp_path / "vids"
    ds.mkdir()
    (ds / "clip.mp4").write_bytes(videos["good"].read_bytes())
    full = {k: v for k, v in os.environ.items() if k not in ("DM4D_SERVER", "DM4D_API_KEY")}
    proc = subprocess.Popen(
        [*DM4D, "eval", str(ds), *args, "--timeout", "100"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=full | (env or {}),
        cwd=tmp_path,
        # Ctrl-C as a terminal delivers it, whatever this suite inherited: a shell starting the
        # suite as a background job (`cmd &` without job control) leaves SIGINT ignored, and
        # the child would inherit that
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    assert proc.stdout is not None
    first = proc.stdout.readline()
    if not first.startswith("batch "):
        proc.kill()
        pytest.fail(first + (proc.stderr.read() if proc.stderr else ""))
    return proc, first.split()[1].rstrip(":")


@pytest.mark.parametrize(
    ("vary", "sets", "message"),
    [
        ([], ["until=export"], "not allowed"),
        ([], ["skinning"], "key=value"),
        ([], ["refine.steps=-1"], "refine_steps"),
        ([], ["skinning=quaternions"], "must be one of"),
        (["refine.steps=5,-3"], [], "variant"),
        (["skinning=lbs,dqs"], ["dynamic.skinning=lbs"], "both --set and --vary"),
        ([], ["nonsense_option=1"], "unknown pipeline setting"),
        ([], ["coarse.mesh_path=/etc/passwd"], "cannot be set by a job"),
    ],
)
def test_bad_specs_fail_before_anything_is_uploaded(
    vary: list[str], sets: list[str], message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        eval_cli.build_spec(vary, sets, None)


def test_folder_is_zipped_under_its_name_without_hidden_files(tmp_path: Path) -> None:
    ds = tmp_path / "mydata"
    (ds / "a" / "views").mkdir(parents=True)
    (ds / "a" / "ref.mp4").write_bytes(b"x" * 10)
    (ds / "a" / "views" / "f.png").write_bytes(b"p")
    (ds / ".git").mkdir()
    (ds / ".git" / "HEAD").write_text("ref")
    (ds / ".DS_Store").write_text("junk")
    dest = tmp_path / "d.zip"
    assert eval_cli.zip_dataset(ds, dest) == 2
    with zipfile.ZipFile(dest) as zf:
        assert sorted(zf.namelist()) == ["mydata/a/ref.mp4", "mydata/a/views/f.png"]
        assert zf.getinfo("mydata/a/ref.mp4").compress_type == zipfile.ZIP_STORED


def test_zipping_is_bounded(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ds = tmp_path / "many"
    ds.mkdir()
    for i in range(5):
        (ds / f"{i}.mp4").write_bytes(b"0123456789")
    monkeypatch.setattr(eval_cli, "MAX_MEMBERS", 4)
    with pytest.raises(ValueError, match="more than 4 files"):
        eval_cli.zip_dataset(ds, tmp_path / "x.zip")
    monkeypatch.setattr(eval_cli, "MAX_MEMBERS", 100)
    monkeypatch.setattr(eval_cli, "MAX_ZIP_INPUT_BYTES", 40)
    with pytest.raises(ValueError, match="more than"):
        eval_cli.zip_dataset(ds, tmp_path / "y.zip")
    assert not (tmp_path / "y.zip").exists()
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no files"):
        eval_cli.zip_dataset(tmp_path / "empty", tmp_path / "z.zip")


def test_ablation_table_text() -> None:
    report = {
        "metrics": [
            {"key": "chamfer", "direction": "lower"},
            {"key": "ref_psnr", "direction": "higher"},
            {"key": "lpips", "direction": "lower"},
        ],
        "ablation": [
            {
                "label": "dynamic.skinning=lbs",
                "items": 2,
                "succeeded": 2,
                "metrics": {
                    "chamfer": {"mean": 0.0123, "best": True},
                    "ref_psnr": {"mean": 20.5, "best": False},
                    "lpips": {"mean": None},
                },
            },
            {
                "label": "dynamic.skinning=dqs",
                "items": 2,
                "succeeded": 1,
                "metrics": {
                    "chamfer": {"mean": 0.02, "best": False},
                    "ref_psnr": {"mean": 21.25, "best": True},
                    "lpips": {"mean": None},
                },
            },
        ],
        "absent": {"lpips": "no LPIPS weights registered"},
    }
    lines = eval_cli.ablation_table(report).splitlines()
    assert lines[0].split() == ["variant", "ok", "chamfer↓", "ref_psnr↑"]
    assert lines[2].split() == ["dynamic.skinning=lbs", "2/2", "0.0123*", "20.50"]
    assert lines[3].split() == ["dynamic.skinning=dqs", "1/2", "0.02", "21.25*"]
    assert lines[4] == "absent: lpips (no LPIPS weights registered)"


class FakeBatches:
    """``BatchClient``'s calls, scripted: the batch is running for ``running`` polls."""

    def __init__(self, running: int, fail_get: int = 0, interrupt: bool = False) -> None:
        self.running = running
        self.fail_get = fail_get
        self.interrupt = interrupt
        self.canceled: list[str] = []
        self.gets = 0

    def batch(self, done: bool) -> dict:
        item = {"item": "bend", "variant": {"dynamic.skinning": "lbs"}, "job_id": "j1"}
        return {
            "id": "b1",
            "layout": "synth",
            "state": "completed" if done else "running",
            "items": [{**item, "state": "succeeded" if done else "running", "stage": "refine",
                       "progress": 1.0 if done else 0.5}],
            "counts": {"succeeded": 1} if done else {"running": 1},
            "report": {"json": "x"} if done else None,
            "finished_at": "2026-01-01T00:00:00Z" if done else None,
        }  # fmt: skip

    def create(self, zip_path: Path, spec: dict) -> dict:
        return self.batch(False)

    def get(self, batch_id: str) -> dict:
        self.gets += 1
        if self.interrupt:
            raise KeyboardInterrupt
        if self.fail_get:
            self.fail_get -= 1
            raise httpx.ConnectError("refused")
        self.running -= 1
        return self.batch(self.running <= 0)

    def cancel(self, batch_id: str) -> dict:
        self.canceled.append(batch_id)
        return {}

    def download_reports(self, batch_id: str, out: Path) -> list[Path]:
        out.mkdir(parents=True, exist_ok=True)
        report = {"metrics": [{"key": "chamfer", "direction": "lower"}], "ablation": [
            {"label": "dynamic.skinning=lbs", "items": 1, "succeeded": 1,
             "metrics": {"chamfer": {"mean": 0.5, "best": False}}}]}  # fmt: skip
        paths = [out / f"report.{f}" for f in ("json", "html", "csv")]
        paths[0].write_text(json.dumps(report))
        for p in paths[1:]:
            p.write_text("x")
        return paths


@pytest.fixture
def fast_poll(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(eval_cli, "POLL_S", 0.01)
    monkeypatch.setattr(eval_cli.time, "sleep", lambda s: None)


def test_run_batch_follows_to_the_report_through_dropped_requests(
    tmp_path: Path, fast_poll: None, capsys: pytest.CaptureFixture[str]
) -> None:
    fake = FakeBatches(running=3, fail_get=2)
    progress = eval_cli.Progress(tty=False)
    rc = eval_cli.run_batch(fake, tmp_path / "d.zip", {}, tmp_path / "out", 0, progress)  # type: ignore[arg-type]
    assert rc == 0
    assert fake.gets == 5 and not fake.canceled
    out = capsys.readouterr()
    assert "dynamic.skinning=lbs  1/1" in out.out
    assert "downloaded" in out.out and (tmp_path / "out" / "report.csv").exists()
    assert "bend [skinning=lbs]: refine" in out.err and "bend [skinning=lbs]: succeeded" in out.err


def test_run_batch_gives_up_after_too_many_dropped_requests(
    tmp_path: Path, fast_poll: None
) -> None:
    fake = FakeBatches(running=3, fail_get=eval_cli.POLL_RETRIES)
    with pytest.raises(httpx.ConnectError):
        eval_cli.run_batch(fake, tmp_path / "d.zip", {}, tmp_path / "o", 0, eval_cli.Progress())  # type: ignore[arg-type]


def test_run_batch_timeout_and_interrupt_cancel_the_batch(tmp_path: Path, fast_poll: None) -> None:
    fake = FakeBatches(running=10**6)
    clock = iter(range(0, 10**6, 10))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(eval_cli.time, "monotonic", lambda: float(next(clock)))
        with pytest.raises(eval_cli.EvalError, match="did not finish within 25 s; canceled"):
            eval_cli.run_batch(fake, tmp_path / "d.zip", {}, None, 25, eval_cli.Progress())  # type: ignore[arg-type]
    assert fake.canceled == ["b1"]
    fake = FakeBatches(running=5, interrupt=True)
    assert eval_cli.run_batch(fake, tmp_path / "d.zip", {}, None, 0, eval_cli.Progress()) == 130  # type: ignore[arg-type]
    assert fake.canceled == ["b1"]


# -- error paths (the real CLI; no traceback, one line) ------------------------------------
def test_local_errors_exit_2(tmp_path: Path) -> None:
    (tmp_path / "notzip.zip").write_text("not a zip")
    cases = [
        (["nowhere"], "no such dataset folder or zip"),
        ([str(tmp_path / "notzip.zip")], "is not a zip file"),
        ([str(tmp_path), "--vary", "skinnig=lbs"], "did you mean"),
        ([str(tmp_path), "--set", "until=export"], "not allowed"),
        ([str(tmp_path), "--server", "http://127.0.0.1:9"], "an API key is needed"),
    ]
    for args, message in cases:
        proc = run_eval(*args, timeout=60, cwd=tmp_path)
        assert proc.returncode == 2, (args, proc.stderr)
        assert message in one_line_error(proc), (args, proc.stderr)


def test_server_down_is_one_line(tmp_path: Path, videos: dict[str, Path]) -> None:
    ds = tmp_path / "vids"
    ds.mkdir()
    (ds / "a.mp4").write_bytes(videos["good"].read_bytes())
    port = free_port()  # nothing listens there
    proc = run_eval(str(ds), "--server", f"http://127.0.0.1:{port}", "--api-key", "k", timeout=60)
    assert proc.returncode == 1, proc.stderr
    line = one_line_error(proc)
    assert f"cannot reach the dm4d server at http://127.0.0.1:{port}" in line, line
    # DM4D_SERVER and DM4D_API_KEY stand in for the flags
    env = {"DM4D_SERVER": f"http://127.0.0.1:{port}", "DM4D_API_KEY": "k"}
    proc = run_eval(str(ds), timeout=60, env=env)
    assert proc.returncode == 1 and "cannot reach" in one_line_error(proc), proc.stderr


@pytest.fixture
def batch_stack(redis_url: str, tmp_path: Path):
    s = Stack(
        redis_url,
        tmp_path / "data",
        max_upload_bytes=2_000_000,
        max_active_jobs_per_key=20,
    )
    yield s
    s.close()


pytest_redis = pytest.mark.redis


@pytest_redis
def test_bad_dataset_gets_the_servers_message(batch_stack: Stack, tmp_path: Path) -> None:
    ds = tmp_path / "junk"
    ds.mkdir()
    (ds / "notes.txt").write_text("neither videos nor a synth folder\n")
    proc = run_eval(
        str(ds), "--server", batch_stack.api.url, "--api-key", ALICE, timeout=60, cwd=tmp_path
    )
    assert proc.returncode == 1, proc.stderr
    line = one_line_error(proc)
    assert line.startswith("dm4d eval: the server refused: 422 invalid_dataset: "), line
    # a wrong key says so
    proc = run_eval(
        str(ds), "--server", batch_stack.api.url, "--api-key", "wrong", timeout=60, cwd=tmp_path
    )
    assert proc.returncode == 1 and "401" in one_line_error(proc), proc.stderr
    assert "check --api-key" in one_line_error(proc)


@pytest_redis
def test_failed_items_exit_1_and_still_download_the_report(
    batch_stack: Stack, tmp_path: Path, videos: dict[str, Path]
) -> None:
    batch_stack.start_worker(DM4D_STUB_FAIL_SEED="2")
    ds = tmp_path / "vids"
    ds.mkdir()
    (ds / "clip.mp4").write_bytes(videos["good"].read_bytes())
    out = tmp_path / "rep"
    proc = run_eval(
        str(ds),
        "--server",
        batch_stack.api.url,
        "--api-key",
        ALICE,
        "--vary",
        "seed=1,2",
        "--out",
        str(out),
        "--timeout",
        "100",
        timeout=120,
    )
    assert proc.returncode == 1, proc.stdout + proc.stderr + batch_stack.logs()
    line = one_line_error(proc)
    assert "1 failed of 2 items" in line, line
    assert "seed=2" in line, line
    report = json.loads((out / "report.json").read_text())
    assert report["counts"] == {"succeeded": 1, "failed": 1}
    assert [r["label"] for r in report["ablation"]] == ["seed=1", "seed=2"]
    assert (out / "report.html").read_text().lower().startswith("<!doctype html>")
    rows = list(csv.DictReader(io.StringIO((out / "report.csv").read_text())))
    assert sorted(r["state"] for r in rows) == ["failed", "succeeded"]
    assert "seed=1" in proc.stdout and "1/1" in proc.stdout  # the table on the terminal


@pytest_redis
def test_ctrl_c_cancels_the_batch_and_exits_130(
    batch_stack: Stack, tmp_path: Path, videos: dict[str, Path]
) -> None:
    batch_stack.start_worker(DM4D_STUB_STEP_S="0.5", DM4D_STUB_STEPS="40")
    proc, bid = _start_eval(
        tmp_path, videos, ["--server", batch_stack.api.url, "--api-key", ALICE,
                           "--vary", "seed=1,2,3"],
    )  # fmt: skip
    try:
        with batch_stack.client() as c:
            deadline = time.monotonic() + 60
            while c.get(f"/v1/batches/{bid}").json()["counts"].get("running", 0) == 0:
                assert time.monotonic() < deadline, batch_stack.logs()
                time.sleep(0.2)
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=60)
            assert proc.returncode == 130, err
            assert f"canceling batch {bid}" in err and "Traceback" not in err, err
            batch = c.get(f"/v1/batches/{bid}").json()
            assert batch["cancel_requested"] is True
            deadline = time.monotonic() + 60
            while batch["report"] is None:  # every item ends canceled; the report follows
                assert time.monotonic() < deadline, batch
                time.sleep(0.3)
                batch = c.get(f"/v1/batches/{bid}").json()
            assert batch["state"] == "canceled"
            assert batch["counts"].get("canceled", 0) >= 1
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


@pytest.mark.redis
def test_ctrl_c_on_the_embedded_service_cancels_and_leaves_nothing_running(
    tmp_path: Path, videos: dict[str, Path]
) -> None:
    from dm4d_stub_runner import SPEC as STUB

    data = tmp_path / "svc"
    proc, _ = _start_eval(
        tmp_path, videos, ["--vary", "seed=1,2", "--data-dir", str(data)],
        {"DM4D_STAGE_RUNNER": STUB, "DM4D_STUB_STEP_S": "0.5", "DM4D_STUB_STEPS": "40"},
    )  # fmt: skip
    try:
        assert service_processes(data)  # the embedded service runs
        time.sleep(2)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 130, err
        assert "canceled" in err and "stopping the embedded service" in err, err
        assert "Traceback" not in err, err
        assert not service_processes(data), service_processes(data)
        assert (data / "logs").is_dir()  # --data-dir is kept
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


# -- the acceptance test: one command, real Redis, real workers, the real pipeline ---------
def synth_dataset(root: Path, scenes: list[str]) -> Path:
    root.mkdir(parents=True)
    for scene in scenes:
        subprocess.run(
            [*DM4D, "synth", scene, "--out", str(root / scene), "--frames", "4", "--res", "64",
             "--supersample", "1"],
            check=True,
            capture_output=True,
            timeout=120,
        )  # fmt: skip
    return root


def check_ablation(out: Path, scenes: list[str], skinnings: list[str], stdout: str) -> None:
    n = len(scenes) * len(skinnings)
    report = json.loads((out / "report.json").read_text())
    assert report["counts"] == {"succeeded": n}, report["failed"]
    assert report["batch"]["vary"] == {"dynamic.skinning": skinnings}
    labels = [f"dynamic.skinning={s}" for s in skinnings]
    assert [row["label"] for row in report["ablation"]] == labels
    for row in report["ablation"]:
        assert row["items"] == len(scenes) and row["succeeded"] == len(scenes)
        for key in TRUTH_METRICS + ("ref_psnr", "ref_mask_iou", "temporal_smoothness"):
            cell = row["metrics"][key]
            assert cell["n"] == len(scenes), (key, cell)
            assert math.isfinite(cell["mean"]), (key, cell)
        assert row["metrics"]["chamfer"]["mean"] > 0
        # 1 = the truth's motion, 0 = not moving: a few dynamic steps barely move the mesh
        assert -1.0 < row["metrics"]["motion_fidelity"]["mean"] <= 1.0
        assert 0 < row["metrics"]["normal_consistency"]["mean"] <= 1.0
        # no weights registered: the learned metrics are absent with a reason, never 0
        assert row["metrics"]["lpips"]["mean"] is None
    assert "lpips" in report["absent"]
    assert sorted({r["item"] for r in report["items"]}) == sorted(scenes)
    rows = list(csv.DictReader(io.StringIO((out / "report.csv").read_text())))
    assert len(rows) == n
    assert {r["state"] for r in rows} == {"succeeded"}
    assert sorted(r["variant.dynamic.skinning"] for r in rows) == sorted(skinnings * len(scenes))
    assert all(math.isfinite(float(r["chamfer"])) for r in rows)
    page = (out / "report.html").read_text()
    assert "<caption>Ablation" in page
    for label in labels:
        assert label in page
    # the table on the terminal: a row per variant, every item succeeded
    for s in skinnings:
        line = next(ln for ln in stdout.splitlines() if ln.startswith(f"dynamic.skinning={s} "))
        assert f"{len(scenes)}/{len(scenes)}" in line, line


def acceptance(tmp_path: Path, scenes: list[str], skinnings: list[str], timeout: float) -> None:
    ds = synth_dataset(tmp_path / "synth", scenes)
    out = tmp_path / "report"
    t0 = time.monotonic()
    proc = run_eval(
        str(ds),
        "--vary",
        f"skinning={','.join(skinnings)}",
        *tiny_sets(),
        "--workers",
        "2",
        "--data-dir",
        str(tmp_path / "svc"),
        "--out",
        str(out),
        "--timeout",
        str(int(timeout - 60)),
        timeout=timeout,
        cwd=tmp_path,
    )
    seconds = time.monotonic() - t0
    logs = ""
    if proc.returncode != 0:
        logs = "\n".join(
            f"--- {p.name}\n{p.read_text(errors='replace')[-4000:]}"
            for p in sorted((tmp_path / "svc" / "logs").glob("*.log"))
        )
    assert proc.returncode == 0, proc.stdout + proc.stderr + logs
    print(f"dm4d eval: {len(scenes)} scenes x {len(skinnings)} variants in {seconds:.0f} s")
    check_ablation(out, scenes, skinnings, proc.stdout)
    # the embedded service is gone: no process of it is left
    assert not service_processes(tmp_path / "svc"), service_processes(tmp_path / "svc")


def service_processes(data_dir: Path) -> list[int]:
    """Live processes whose command line or environment names ``data_dir``."""
    needle = str(data_dir).encode()
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            if (proc / "stat").read_text().split()[2] == "Z":
                continue
            if (
                needle in (proc / "cmdline").read_bytes()
                or needle in (proc / "environ").read_bytes()
            ):
                found.append(int(proc.name))
        except OSError:
            continue
    return found


@pytest.mark.redis
@pytest.mark.timeout(1000)
def test_eval_synthetic_ablation_issue_17(tmp_path: Path) -> None:
    """The issue's acceptance: 4 scenes x lbs/dqs/hybrid = 12 items from one command.
    About 70 s on a quiet 2-core machine (2 workers); 6 min while other test runs shared
    the cores, hence the generous timeouts."""
    acceptance(tmp_path, ["bend", "limb", "twist", "swing"], ["lbs", "dqs", "hybrid"], 900)


def test_eval_is_a_dm4d_command() -> None:
    proc = subprocess.run([*DM4D, "eval", "--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0
    for flag in ("--vary", "--set", "--server", "--api-key", "--out", "--name", "--timeout"):
        assert flag in proc.stdout
