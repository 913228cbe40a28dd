"""``dm4d eval DATASET``: run a batch evaluation (a dataset x a grid of settings) on a dm4d
server, follow it, download its report and print the ablation table.

With ``--server`` (or ``DM4D_SERVER``) it talks to that server; without, it starts the
embedded service for the run (``dm4d serve`` as a child process: private Redis, API,
workers, reaper) and stops it afterwards. The batch API is ``service.batches_api``;
docs/evaluation.md describes the command, the API and the report.

Registration imports nothing heavy; the command imports what it needs when it runs.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import secrets
import shutil
import signal
import sys
import tempfile
import time
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from service.cli import _err, _out

PROG = "dm4d eval"
# what a folder given as DATASET may hold before it is zipped (the server has its own limits)
MAX_MEMBERS = 20_000
MAX_ZIP_INPUT_BYTES = 8 * 2**30
STORED = (".png", ".jpg", ".jpeg", ".webp", ".mp4", ".mov", ".webm", ".mkv", ".avi", ".npz")
REPORTS = ("json", "html", "csv")
POLL_S = 1.0
POLL_RETRIES = 10
READY_TIMEOUT_S = 120.0
STOP_TIMEOUT_S = 90.0
EMBEDDED_MAX_ACTIVE = 10_000

EPILOG = """\
DATASET is a folder or a .zip of one of the dataset layouts (docs/datasets.md): a
`dm4d synth` output folder or a folder of them (with ground truth), Consistent4D objects,
or a plain folder of videos. A folder is zipped to a temporary file first.

--vary KEY=V1,V2,... tries each value (repeatable: the items are the dataset's items x the
cartesian product of every --vary, first key slowest); --set KEY=VALUE sets an option of
every item. Keys are the pipeline's dotted keys as `dm4d run --set` takes them
(dynamic.skinning, refine.steps), the service's option names (preset, n_frames,
refine_steps) or a bare setting name one section has (skinning -> dynamic.skinning).
Values are JSON where they parse (10, true, null), else text; a --vary value list may
also be a JSON array, for text values that hold commas
(--vary 'preprocess.box=["0,0,8,8","4,4,12,12"]').

environment:
  DM4D_SERVER    the server's URL when --server is not given (without either, an
                 embedded service is started for the run and stopped after it)
  DM4D_API_KEY   the API key when --api-key is not given (needed with a server)

examples:
  dm4d eval out/synth --vary skinning=lbs,dqs,hybrid
  dm4d eval data.zip --vary dynamic.steps=100,300 --set preset=preview --out out/ablation
  dm4d eval out/synth --server https://dm4d.example --api-key KEY --vary skinning=lbs,dqs

exit status: 0 the batch completed and every item succeeded; 1 an item failed (the report
is still downloaded), the batch was canceled, the server refused the batch (its message
on one line) or could not be reached; 2 bad arguments or DATASET; 130 interrupted
(Ctrl-C cancels the batch on the server first)."""


class EvalError(Exception):
    """One line for stderr, and the exit status."""

    def __init__(self, message: str, status: int = 1) -> None:
        super().__init__(message)
        self.status = status


# -- arguments ---------------------------------------------------------------------------
def register_eval(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "eval",
        help="evaluate a dataset x a grid of settings (batch), download the report",
        description=(
            "Upload DATASET as a batch: one job per dataset item and variant of --vary, each "
            "running every stage and the evaluate stage. Follow it (progress over items and "
            "stages), download report.json, report.html and report.csv to --out and print "
            "the ablation table. Ctrl-C cancels the batch on the server."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dataset", type=Path, metavar="DATASET", help="a dataset folder or .zip")
    p.add_argument(
        "--vary",
        action="append",
        default=[],
        metavar="KEY=V1,V2",
        help="a setting and the values to try (repeatable)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an option of every item (repeatable), as in dm4d run --set / dm4d submit --set",
    )
    p.add_argument(
        "--server",
        default=os.environ.get("DM4D_SERVER") or None,
        help="the server's URL (default $DM4D_SERVER; without either: an embedded service)",
    )
    p.add_argument(
        "--api-key",
        default=os.environ.get("DM4D_API_KEY") or None,
        help="API key (default $DM4D_API_KEY; the embedded service makes its own)",
    )
    p.add_argument(
        "--out", type=Path, default=None, help="report folder (default ./eval-<batch id>)"
    )
    p.add_argument("--name", default=None, help="a label for the batch")
    p.add_argument(
        "--workers",
        type=_positive_int,
        default=1,
        help="embedded service only: worker processes (default 1)",
    )
    p.add_argument(
        "--data-dir",
        type=Path,
        default=None,
        help="embedded service only: its data folder, kept afterwards (default a temporary "
        "folder, removed afterwards)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="give up (cancel the batch, exit 1) after this long; 0: no limit (default)",
    )
    p.set_defaults(func=_eval)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _option_key(name: str) -> str:
    """A --set key as the server takes it: a job option's name or dotted key as is, else
    the pipeline setting it names (a bare name resolved as the batch API resolves it)."""
    from api_schema.jobs import option_names
    from api_schema.settings import SettingError, resolve_setting_key

    if name in option_names():
        return name
    try:
        return resolve_setting_key(name)
    except SettingError as exc:
        from api_schema.jobs import suggest_option

        hint = suggest_option(name)
        if hint and "did you mean" not in str(exc):
            raise ValueError(f"{exc}; did you mean {hint!r}?") from None
        raise ValueError(str(exc)) from None


def parse_vary(items: list[str]) -> dict[str, list[Any]]:
    """``--vary KEY=V1,V2`` items as the spec's ``vary``: canonical keys (as the server
    makes them, ``api_schema.batches.vary_key``), values parsed as --set parses them."""
    from api_schema.batches import vary_key
    from api_schema.settings import SettingError
    from service.cli import parse_sets

    out: dict[str, list[Any]] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--vary must look like key=v1,v2, got {item!r}")
        key, text = (s.strip() for s in item.split("=", 1))
        if not key:
            raise ValueError(f"--vary has no key: {item!r}")
        values: list[Any] | None = None
        if text.startswith("["):
            with contextlib.suppress(json.JSONDecodeError):
                parsed = json.loads(text)
                values = parsed if isinstance(parsed, list) else None
        if values is None:
            parts = [p.strip() for p in text.split(",")]
            if any(not p for p in parts):
                raise ValueError(f"--vary {key}: an empty value in {text!r}")
            values = [parse_sets([f"v={p}"])["v"] for p in parts]
        try:
            canon = vary_key(key)
        except SettingError as exc:
            raise ValueError(f"--vary {key}: {exc}") from None
        if canon in out:
            raise ValueError(f"--vary {canon} is given twice")
        if any(isinstance(v, list | dict) for v in values):
            raise ValueError(
                f"--vary {key}: each value must be a number, text, true, false or null "
                '(a box or points as text: "x0,y0,x1,y1")'
            )
        if len({json.dumps(v) for v in values}) != len(values):
            raise ValueError(f"--vary {key}: a value is repeated")
        out[canon] = values
    return out


def build_spec(vary: list[str], sets: list[str], name: str | None) -> dict[str, Any]:
    """The batch spec of the command line, checked here first (every variant's options
    must be valid job options) so a typo fails before anything is uploaded; ValueError
    with one line."""
    from pydantic import ValidationError

    from api_schema import JobOptions
    from api_schema.batches import BatchSpec, apply_variant, variants
    from service.cli import one_line_errors, parse_sets

    raw = parse_sets(sets)
    options: dict[str, Any] = {}
    for key, value in raw.items():
        canon = _option_key(key)
        if canon == "until":
            raise ValueError("--set until is not allowed: batch items run every stage")
        if canon in options:
            raise ValueError(f"--set {canon} is given twice")
        options[canon] = value
    if isinstance(options.get("webhook_events"), str):
        options["webhook_events"] = [e.strip() for e in options["webhook_events"].split(",")]
    grid = parse_vary(vary)
    overlap = sorted(set(grid) & set(options))
    if overlap:
        raise ValueError(f"{overlap[0]} is given to both --set and --vary")
    for variant in variants(grid):
        try:
            JobOptions.model_validate(apply_variant(options, variant))
        except ValidationError as exc:
            where = f" (variant {json.dumps(variant)})" if variant else ""
            errors = [dict(e) for e in exc.errors()]
            raise ValueError(one_line_errors(errors) + where) from None
    try:
        spec = BatchSpec(options=options, vary=grid, name=name)
    except ValidationError as exc:
        raise ValueError(one_line_errors([dict(e) for e in exc.errors()])) from None
    return spec.model_dump(mode="json", exclude_none=True)


# -- the dataset -------------------------------------------------------------------------
def zip_dataset(folder: Path, dest: Path) -> int:
    """Zip ``folder`` (its name the archive's one top-level folder, so a single synth
    folder keeps its name and a folder of items is unwrapped by the server) to ``dest``,
    streaming each file; hidden names and symlinked folders are left out. ValueError when
    it holds nothing or more than :data:`MAX_MEMBERS` files or
    :data:`MAX_ZIP_INPUT_BYTES` bytes (counted before anything is written). Returns the
    number of files."""
    root = folder.resolve()
    top = root.name or "dataset"
    files: list[tuple[Path, str]] = []
    total = 0
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for fname in sorted(filenames):
            if fname.startswith("."):
                continue
            path = Path(dirpath) / fname
            if not path.is_file():
                continue
            files.append((path, f"{top}/{path.relative_to(root).as_posix()}"))
            if len(files) > MAX_MEMBERS:
                raise ValueError(f"{folder} holds more than {MAX_MEMBERS} files")
            total += path.stat().st_size
            if total > MAX_ZIP_INPUT_BYTES:
                raise ValueError(f"{folder} holds more than {MAX_ZIP_INPUT_BYTES >> 30} GiB")
    if not files:
        raise ValueError(f"{folder} holds no files")
    with zipfile.ZipFile(dest, "w", allowZip64=True) as zf:
        for path, arc in files:
            method = zipfile.ZIP_STORED if path.suffix.lower() in STORED else zipfile.ZIP_DEFLATED
            zf.write(path, arc, compress_type=method, compresslevel=1)
    return len(files)


@contextlib.contextmanager
def dataset_zip(path: Path) -> Iterator[Path]:
    """``path`` itself when it is a zip, else a temporary zip of the folder."""
    if path.is_file():
        if not zipfile.is_zipfile(path):
            raise EvalError(f"{path} is not a zip file (give a dataset folder or a .zip)", 2)
        yield path
        return
    if not path.is_dir():
        raise EvalError(f"no such dataset folder or zip: {path}", 2)
    with tempfile.TemporaryDirectory(prefix="dm4d-eval-") as tmp:
        dest = Path(tmp) / "dataset.zip"
        try:
            n = zip_dataset(path, dest)
        except ValueError as exc:
            raise EvalError(str(exc), 2) from None
        _err(f"{PROG}: zipped {n} files of {path} ({dest.stat().st_size / 2**20:.1f} MiB)")
        yield dest


# -- the embedded service ----------------------------------------------------------------
class Embedded:
    """``dm4d serve`` as a child process for the length of one run: a private Redis, the
    API on a free local port, ``workers`` workers and the reaper, with a key of its own.
    ``stop()`` ends it as Ctrl-C ends ``dm4d serve`` (running stages checkpoint)."""

    def __init__(self, workers: int, data_dir: Path | None) -> None:
        self.workers = workers
        self.keep = data_dir is not None
        self.data_dir = (
            Path(data_dir) if data_dir is not None else Path(tempfile.mkdtemp(prefix="dm4d-ev-"))
        )
        self.key = secrets.token_hex(24)
        self.url = ""
        self.proc: Any = None

    def start(self) -> Embedded:
        from service.cli import _wait_ready, dm4d_argv
        from service.embedded import free_port, spawn

        port = free_port()
        self.url = f"http://127.0.0.1:{port}"
        env = dict(os.environ)
        for name in ("REDIS_URL", "DM4D_SERVER", "DM4D_API_KEY"):
            env.pop(name, None)  # its own Redis; the key below
        env["DM4D_API_KEYS"] = f"eval:{self.key}"
        env["DM4D_MODE"] = "development"  # as dm4d serve without DM4D_API_KEYS
        env["DM4D_DATA_DIR"] = str(self.data_dir.resolve())
        # the service is this run's alone: every item of the batch may be queued at once
        env.setdefault("DM4D_MAX_ACTIVE_JOBS_PER_KEY", str(EMBEDDED_MAX_ACTIVE))
        self.data_dir.mkdir(parents=True, exist_ok=True)
        argv = [
            *dm4d_argv(),
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--data-dir",
            str(self.data_dir.resolve()),
            "--workers",
            str(self.workers),
        ]
        self.proc = spawn(argv, env, self.data_dir / "serve.log")
        _err(f"{PROG}: starting the embedded service (data and logs: {self.data_dir})")
        if not _wait_ready(self.url, READY_TIMEOUT_S, [self.proc]):
            tail = self.log_tail()
            self.stop()
            raise EvalError(
                "the embedded service did not come up"
                + (f" ({tail})" if tail else "")
                + f"; see {self.data_dir}/serve.log and {self.data_dir}/logs/"
            )
        return self

    def log_tail(self) -> str:
        try:
            lines = (self.data_dir / "serve.log").read_text(errors="replace").splitlines()
        except OSError:
            return ""
        lines = [ln for ln in lines if ln.strip()]
        return lines[-1][:300] if lines else ""

    def stop(self) -> None:
        from service.embedded import stop_process

        if self.proc is not None:
            stop_process(self.proc, STOP_TIMEOUT_S, signal.SIGTERM)
            self.proc = None
        if not self.keep:
            shutil.rmtree(self.data_dir, ignore_errors=True)


# -- the batch ---------------------------------------------------------------------------
class BatchClient:
    """The batch calls of the API on top of ``Dm4dClient`` (its auth and downloads)."""

    def __init__(self, server: str, api_key: str, timeout_s: float = 60.0) -> None:
        from service.client import Dm4dClient

        self.client = Dm4dClient(server, api_key, timeout_s)
        self.http = self.client.http

    def close(self) -> None:
        self.client.close()

    def create(self, zip_path: Path, spec: dict[str, Any]) -> dict[str, Any]:
        from service.client import _raise_for

        with zip_path.open("rb") as fh:
            resp = self.http.post(
                "/v1/batches",
                files={"dataset": ("dataset.zip", fh, "application/zip")},
                data={"spec": json.dumps(spec)},
            )
        _raise_for(resp)
        return dict(resp.json())

    def get(self, batch_id: str) -> dict[str, Any]:
        from service.client import _raise_for

        resp = self.http.get(f"/v1/batches/{batch_id}")
        _raise_for(resp)
        return dict(resp.json())

    def cancel(self, batch_id: str) -> dict[str, Any]:
        from service.client import _raise_for

        resp = self.http.post(f"/v1/batches/{batch_id}/cancel", timeout=15.0)
        _raise_for(resp)
        return dict(resp.json())

    def download_reports(self, batch_id: str, out: Path) -> list[Path]:
        return [
            self.client.download(f"/v1/batches/{batch_id}/report.{fmt}", out / f"report.{fmt}")
            for fmt in REPORTS
        ]


def _finished(batch: dict[str, Any]) -> bool:
    """The report is written, or the batch ended without one (its ``error`` says why):
    nothing more will happen to it."""
    return batch.get("report") is not None or batch.get("finished_at") is not None


def _label(item: dict[str, Any]) -> str:
    variant = item.get("variant") or {}
    vals = ", ".join(f"{k.rsplit('.', 1)[-1]}={_text(v)}" for k, v in variant.items())
    return f"{item.get('item')}" + (f" [{vals}]" if vals else "")


def _text(v: Any) -> str:
    return v if isinstance(v, str) else json.dumps(v)


@dataclass
class Progress:
    """Progress over items and stages: one line redrawn on a terminal, else a line per
    item that changes state or stage."""

    write: Callable[[str], None] = _err
    tty: bool = field(default_factory=lambda: sys.stderr.isatty())
    seen: dict[str, tuple[str, str | None]] = field(default_factory=dict)
    last: str = ""

    def update(self, batch: dict[str, Any]) -> None:
        items = batch.get("items") or []
        n = len(items)
        ended = [it for it in items if it["state"] in ("succeeded", "failed", "canceled")]
        failed = sum(1 for it in items if it["state"] == "failed")
        frac = (sum(float(it.get("progress") or 0.0) for it in items) / n) if n else 0.0
        running = [it for it in items if it["state"] == "running"]
        now = ", ".join(f"{_label(it)} {it.get('stage') or '-'}" for it in running[:3])
        bar_n = int(round(frac * 24))
        line = (
            f"[{'#' * bar_n}{'-' * (24 - bar_n)}] {frac * 100:5.1f}% "
            f"{len(ended)}/{n} items done" + (f", {failed} failed" if failed else "")
        )
        if now:
            line += f" | {now}"
        if self.tty:
            if line != self.last:
                self.last = line
                width = shutil.get_terminal_size((120, 20)).columns
                sys.stderr.write("\r\x1b[K" + line[: max(width - 1, 20)])
                sys.stderr.flush()
            return
        for it in items:
            key = (it["state"], it.get("stage"))
            if self.seen.get(it["job_id"]) == key:
                continue
            self.seen[it["job_id"]] = key
            if it["state"] == "queued" and it.get("stage") is None:
                continue
            what = it["state"] if it["state"] != "running" else f"{it.get('stage') or '-'}"
            err = it.get("error") or {}
            extra = f": {err.get('code')}: {err.get('message')}" if err else ""
            self.write(f"{PROG}: {len(ended)}/{n} {_label(it)}: {what}{extra}")

    def done(self) -> None:
        if self.tty and self.last:
            sys.stderr.write("\n")
            sys.stderr.flush()
            self.last = ""


def ablation_table(report: dict[str, Any]) -> str:
    """The report's ablation table as text: a row per variant (items succeeded / all),
    a column per metric some variant has (mean; ``*`` marks the best of a column)."""
    rows = report.get("ablation") or []
    metrics = report.get("metrics") or []
    shown = [
        m
        for m in metrics
        if any((r.get("metrics") or {}).get(m["key"], {}).get("mean") is not None for r in rows)
    ]
    arrows = {"higher": "↑", "lower": "↓"}
    head = ["variant", "ok"] + [
        f"{m['key']}{arrows.get(m.get('direction', ''), '')}" for m in shown
    ]
    body = []
    for r in rows:
        cells = [str(r.get("label", "")), f"{r.get('succeeded', 0)}/{r.get('items', 0)}"]
        for m in shown:
            cell = (r.get("metrics") or {}).get(m["key"]) or {}
            mean = cell.get("mean")
            text = "-" if mean is None else _num(float(mean))
            cells.append(text + ("*" if cell.get("best") else ""))
        body.append(cells)
    widths = [max(len(row[i]) for row in [head, *body]) for i in range(len(head))]

    def fmt(row: list[str]) -> str:
        return "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths))
        )

    lines = [fmt(head), "  ".join("-" * w for w in widths), *(fmt(r) for r in body)]
    absent = report.get("absent") or {}
    if absent:
        lines.append("absent: " + "; ".join(f"{k} ({v})" for k, v in absent.items()))
    return "\n".join(lines)


def _num(x: float) -> str:
    if not math.isfinite(x):
        return str(x)
    if x != 0 and (abs(x) >= 1e5 or abs(x) < 1e-3):
        return f"{x:.3e}"
    return f"{x:.4g}" if abs(x) < 1 else f"{x:.2f}" if abs(x) < 1000 else f"{x:.0f}"


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def run_batch(
    client: BatchClient,
    zip_path: Path,
    spec: dict[str, Any],
    out: Path | None,
    timeout_s: float = 0.0,
    progress: Progress | None = None,
) -> int:
    """Create the batch, follow it to its report, download the report, print the table.
    Ctrl-C (KeyboardInterrupt) cancels the batch and exits 130."""
    batch = client.create(zip_path, spec)
    bid = batch["id"]
    n = len(batch.get("items") or [])
    _out(f"batch {bid}: {n} items ({batch.get('layout')} dataset)")
    progress = progress or Progress()
    deadline = time.monotonic() + timeout_s if timeout_s > 0 else None
    try:
        while True:
            progress.update(batch)
            if _finished(batch):
                break
            if deadline is not None and time.monotonic() > deadline:
                progress.done()
                _cancel(client, bid)
                raise EvalError(f"batch {bid} did not finish within {timeout_s:g} s; canceled")
            time.sleep(POLL_S)
            batch = _poll(client, bid)
    except KeyboardInterrupt:
        progress.done()
        _cancel(client, bid)
        return 130
    progress.done()
    dest = out or Path(f"eval-{bid}")
    if batch.get("report") is None:
        err = batch.get("error") or {}
        raise EvalError(
            f"batch {bid} {batch.get('state')} without a report: "
            f"{err.get('code')}: {err.get('message')}"
        )
    paths = client.download_reports(bid, dest)
    report = json.loads(paths[0].read_text(encoding="utf-8"))
    _out(ablation_table(report))
    for p in paths:
        _out(f"downloaded {p}")
    counts = batch.get("counts") or {}
    bad = {k: v for k, v in counts.items() if k != "succeeded" and v}
    if batch.get("state") != "completed" or bad:
        summary = ", ".join(f"{v} {k}" for k, v in sorted(bad.items())) or "canceled"
        first = next((it for it in batch.get("items") or [] if it.get("state") == "failed"), None)
        why = ""
        if first and first.get("error"):
            why = f" (first: {_label(first)}: {first['error'].get('code')}: "
            why += f"{first['error'].get('message')})"
        _err(f"{PROG}: batch {bid} {batch.get('state')}: {summary} of {n} items{why}")
        return 1
    return 0


def _poll(client: BatchClient, bid: str) -> dict[str, Any]:
    """``GET`` the batch, riding out a server that drops a few requests (a restart):
    up to :data:`POLL_RETRIES` transport errors in a row."""
    import httpx

    for attempt in range(POLL_RETRIES):
        try:
            return client.get(bid)
        except httpx.TransportError:
            if attempt == POLL_RETRIES - 1:
                raise
            time.sleep(min(0.5 * (attempt + 1), 3.0))
    raise AssertionError("unreachable")


def _cancel(client: BatchClient, bid: str) -> None:
    _err(f"{PROG}: canceling batch {bid}")
    try:
        client.cancel(bid)
        _err(f"{PROG}: batch {bid} canceled")
    except Exception as exc:  # noqa: BLE001 - reported; we are leaving anyway
        _err(f"{PROG}: could not cancel batch {bid}: {exc}")


def _eval(args: argparse.Namespace) -> int:
    import logging

    logging.getLogger("httpx").setLevel(logging.WARNING)
    try:
        spec = build_spec(args.vary, args.set, args.name)
    except ValueError as exc:
        _err(f"{PROG}: {exc}")
        return 2
    if args.server and not args.api_key:
        _err(f"{PROG}: an API key is needed for {args.server}: --api-key KEY or DM4D_API_KEY")
        return 2
    old_term = signal.signal(signal.SIGTERM, _raise_interrupt)
    embedded: Embedded | None = None
    try:
        with dataset_zip(args.dataset) as zip_path:
            server, key = args.server, args.api_key
            if not server:
                embedded = Embedded(args.workers, args.data_dir).start()
                server, key = embedded.url, embedded.key
            client = BatchClient(server, key)
            try:
                return run_batch(client, zip_path, spec, args.out, args.timeout)
            except EvalError:
                raise
            except Exception as exc:
                line = _client_error(exc, server)
                if line is None:
                    raise
                raise EvalError(line) from None
            finally:
                client.close()
    except EvalError as exc:
        _err(f"{PROG}: {exc}")
        return exc.status
    except KeyboardInterrupt:
        _err(f"{PROG}: interrupted")
        return 130
    finally:
        if embedded is not None:
            _err(f"{PROG}: stopping the embedded service")
            with contextlib.suppress(KeyboardInterrupt):
                embedded.stop()
        signal.signal(signal.SIGTERM, old_term)


def _client_error(exc: Exception, server: str) -> str | None:
    """The one line of a server's refusal or a transport error; None for anything else."""
    import httpx

    from service.cli import client_error_line
    from service.client import ClientError

    if isinstance(exc, ClientError | httpx.HTTPError):
        return str(client_error_line(exc, server))
    if isinstance(exc, OSError):
        return f"talking to the dm4d server at {server} failed: {exc}"
    return None
