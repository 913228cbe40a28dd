"""The dashboard in a real browser (Debian's Chromium through Playwright) against a real
server, Redis and a stub-stage worker: sign in, upload through the form, follow a job live
(progress, loss curves), look at the result in the 3D viewer, download it, cancel, see a
failure in words, delete. Any console error or failed request fails a test.

Screenshots (list, running job, finished job at 1280x800 and 390x844) go to
``<tmp_path>/screenshots``; with ``DM4D_UPDATE_DOCS_IMAGES=1`` they are also copied to
docs/images/ (shown in docs/dashboard.md)."""

from __future__ import annotations

import base64
import contextlib
import os
import re
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from svc_stack import ALICE, Stack

pytestmark = [pytest.mark.redis, pytest.mark.browser]
CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--headless",
    "--no-sandbox",
    "--use-angle=swiftshader",  # WebGL on the CPU (the 3D viewer)
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
DESKTOP = {"width": 1280, "height": 800}
PHONE = {"width": 390, "height": 844}
DOCS_IMAGES = Path(__file__).resolve().parents[2] / "docs" / "images"
FAIL_SEED = "13"  # the stub fails a job with this seed in preprocess (DM4D_STUB_FAIL_SEED)


@dataclass
class Guard:
    """Console errors, page errors, failed requests and HTTP errors the page saw."""

    problems: list[str] = field(default_factory=list)
    allowed: list[str] = field(default_factory=list)  # substrings of expected ones

    def watch(self, page: Any) -> None:
        page.on("console", lambda m: m.type == "error" and self.problems.append(m.text))
        page.on("pageerror", lambda e: self.problems.append(f"page error: {e}"))
        page.on(
            "requestfailed",
            lambda r: self.problems.append(f"failed: {r.method} {r.url} {r.failure}"),
        )
        page.on(
            "response",
            lambda r: (
                r.status >= 400
                and self.problems.append(f"HTTP {r.status} {r.request.method} {r.url}")
            ),
        )

    def check(self) -> None:
        left = [p for p in self.problems if not any(a in p for a in self.allowed)]
        assert not left, left


@dataclass
class Dash:
    expect: Any
    page: Any
    guard: Guard
    url: str
    shots: Path


@contextlib.contextmanager
def dashboard(stack: Stack, tmp_path: Path, **worker_env: str) -> Iterator[Dash]:
    """A page in Debian's headless Chromium with a worker running; checks the guard."""
    if not Path(CHROMIUM).exists() and shutil.which("chromium") is None:
        pytest.skip("needs Chromium")
    sync_api = pytest.importorskip("playwright.sync_api")
    stack.start_worker(**worker_env)
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            ctx = browser.new_context(viewport=DESKTOP, accept_downloads=True)
            page = ctx.new_page()
            page.on("dialog", lambda d: d.accept())  # the confirmations of cancel/delete
            guard = Guard()
            guard.watch(page)
            shots = tmp_path / "screenshots"
            shots.mkdir()
            yield Dash(sync_api.expect, page, guard, stack.api.url, shots)
            guard.check()
        finally:
            browser.close()


# elements whose box ends right of the viewport (outside a sideways-scrolling wrapper)
OVERFLOW = """() => {
  const w = document.documentElement.clientWidth, out = [];
  if (document.documentElement.scrollWidth <= w) return out;
  for (const e of document.querySelectorAll('body *')) {
    if (e.closest('.table-wrap') || !e.getClientRects().length) continue;
    const r = e.getBoundingClientRect();
    if (r.right > w + 0.5) out.push(`${e.tagName.toLowerCase()}#${e.id}.${e.className} ${r.right}`);
  }
  return out.slice(0, 8);
}"""


# visible text whose WCAG contrast with its background is under 4.5:1 (3:1 when large)
LOW_CONTRAST = """() => {
  const rgb = (c) => (c.match(/[\\d.]+/g) || []).map(Number);
  const lum = ([r, g, b]) => {
    const f = (v) => { v /= 255; return v <= 0.03928 ? v / 12.92 : ((v + 0.055) / 1.055) ** 2.4; };
    return 0.2126 * f(r) + 0.7152 * f(g) + 0.0722 * f(b);
  };
  const background = (e) => {
    for (; e; e = e.parentElement) {
      const c = rgb(getComputedStyle(e).backgroundColor);
      if (c.length === 3 || c[3] > 0.5) return c.slice(0, 3);
    }
    return [255, 255, 255];
  };
  const out = [];
  let checked = 0;
  for (const e of document.querySelectorAll('body *')) {
    const text = [...e.childNodes].some((n) => n.nodeType === 3 && n.textContent.trim());
    if (!text || !e.getClientRects().length || e.closest('[hidden], .skip')) continue;
    const st = getComputedStyle(e);
    if (st.visibility === 'hidden' || +st.opacity < 0.5) continue;
    const [a, b] = [lum(rgb(st.color).slice(0, 3)), lum(background(e))];
    const ratio = (Math.max(a, b) + 0.05) / (Math.min(a, b) + 0.05);
    checked += 1;
    const px = parseFloat(st.fontSize);
    const large = px >= 24 || (px >= 18.6 && +st.fontWeight >= 700);
    if (!(ratio >= (large ? 3 : 4.5))) out.push(`${e.tagName}.${e.className} ${ratio.toFixed(2)}`);
  }
  return {checked, low: out};
}"""


def screenshots(d: Dash, name: str) -> None:
    """Desktop and phone screenshots of the page; neither may scroll sideways."""
    for size, tag in ((DESKTOP, "desktop"), (PHONE, "phone")):
        d.page.set_viewport_size(size)
        d.page.wait_for_timeout(150)  # the relayout (charts and viewer resize)
        over = d.page.evaluate(OVERFLOW)
        assert not over, f"{name} at {tag}: these reach past the screen's right edge: {over}"
        contrast = d.page.evaluate(LOW_CONTRAST)
        assert contrast["checked"] > 20 and not contrast["low"], (name, tag, contrast)
        path = d.shots / f"dashboard-{name}-{tag}.png"
        height = min(d.page.evaluate("() => document.body.scrollHeight"), 2 * size["height"])
        clip = {"x": 0, "y": 0, "width": size["width"], "height": height}
        d.page.screenshot(path=str(path), full_page=True, clip=clip)
        if os.environ.get("DM4D_UPDATE_DOCS_IMAGES") == "1":
            shutil.copyfile(path, DOCS_IMAGES / path.name)
    d.page.set_viewport_size(DESKTOP)


def upload(d: Dash, video: Path | None, **fields: str) -> str:
    """Fill the new-job form (``video``: None keeps the chosen file), upload, and land on
    the job's page; returns the job id."""
    if video is not None:
        d.page.set_input_files("#file", str(video))
    for name, value in fields.items():
        d.page.fill(f"#{name}", value)
    d.page.click("#submit")
    d.page.wait_for_url(re.compile(r"/dashboard/jobs/[0-9a-f]+$"))
    d.expect(d.page.locator("#upload-progress")).to_have_attribute("value", "1")
    return d.page.url.rsplit("/", 1)[1]


DROP = """([b64, name]) => {
  const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
  const dt = new DataTransfer();
  dt.items.add(new File([bytes], name, {type: 'video/mp4'}));
  const zone = document.getElementById('drop');
  for (const type of ['dragenter', 'dragover', 'drop'])
    zone.dispatchEvent(new DragEvent(type, {dataTransfer: dt, bubbles: true, cancelable: true}));
}"""


def drop_file(d: Dash, video: Path, name: str) -> None:
    """Drop ``video`` (as ``name``) on the form's drop zone, as a drag from the desktop."""
    d.page.evaluate(DROP, [base64.b64encode(video.read_bytes()).decode(), name])


CANVAS_STATS = """() => {
  const c = document.querySelector('#viewer canvas');
  const t = document.createElement('canvas');
  t.width = c.width; t.height = c.height;
  const x = t.getContext('2d');
  x.drawImage(c, 0, 0);
  const d = x.getImageData(0, 0, t.width, t.height).data;
  let drawn = 0, colourful = 0, hash = 0;
  for (let i = 0; i < d.length; i += 4) {
    const bg = Math.abs(d[i] - 0xee) + Math.abs(d[i + 1] - 0xf1) + Math.abs(d[i + 2] - 0xf5);
    if (bg > 30) drawn++;
    if (Math.max(d[i], d[i + 1], d[i + 2]) - Math.min(d[i], d[i + 1], d[i + 2]) > 60) colourful++;
    hash = (Math.imul(hash, 31) + d[i] + 7 * d[i + 1] + 13 * d[i + 2]) >>> 0;
  }
  return {drawn, colourful, total: t.width * t.height, hash};
}"""


def canvas_stats(d: Dash, frames_after: int = 0) -> dict[str, int]:
    """Pixel statistics of the viewer's canvas once it has drawn past ``frames_after``."""
    d.page.wait_for_function(
        f"() => +document.querySelector('#viewer canvas').dataset.frames > {frames_after}"
    )
    return dict(d.page.evaluate(CANVAS_STATS))


def frames(d: Dash) -> int:
    return int(d.page.evaluate("() => +document.querySelector('#viewer canvas').dataset.frames"))


def pct(d: Dash) -> int:
    return int(d.page.inner_text("#job-progress").rstrip("%") or 0)


def test_dashboard_job_end_to_end(stack: Stack, videos: dict[str, Path], tmp_path: Path) -> None:
    """Sign in by link, upload, progress and loss curves grow live, the job succeeds, the
    3D viewer draws an animated, vertex-coloured mesh, USD and GLB download."""
    with dashboard(stack, tmp_path, DM4D_STUB_PREVIEW="1", DM4D_STUB_3D="1") as d:
        page, expect = d.page, d.expect
        page.goto(f"{d.url}/#key={ALICE}")  # / redirects to /dashboard
        assert page.title() == "dm4d — jobs"
        assert "#key" not in page.url  # the key is moved out of the address bar
        # the options come from the API schema, with their limits and help
        expect(page.locator("#n_frames")).to_have_attribute("max", "512")
        expect(page.locator("#n_frames-help")).to_contain_text("1–512")
        job_id = upload(d, videos["good"], refine_steps="3", dynamic_steps="200", name="e2e")
        expect(page.locator("#job-title")).to_have_text("e2e")
        # progress and the dynamic stage's loss curve advance while it runs
        page.wait_for_function(
            "() => { const p = parseInt(document.getElementById('job-progress').textContent);"
            " return p > 0 && p < 100; }",
            timeout=30_000,
        )
        first = pct(d)
        chart = page.locator('.chart[data-chart-stage="dynamic"]')
        expect(chart).to_have_attribute("data-points", re.compile(r"^\d+$"), timeout=30_000)
        points = int(chart.get_attribute("data-points") or 0)
        page.wait_for_function(
            "n => +document.querySelector('.chart[data-chart-stage=\"dynamic\"]')"
            ".dataset.points > n",
            arg=points,
        )
        assert page.get_attribute("#job-state", "data-state") == "running"
        assert pct(d) > first
        expect(page.locator("#job-state")).to_have_text("succeeded", timeout=60_000)
        expect(page.locator("#job-progress")).to_have_text("100%")
        assert int(chart.get_attribute("data-points") or 0) > points
        assert chart.locator("canvas").count() >= 1  # uPlot drew it
        # the timeline: every stage done, with its time
        stages = page.locator("#timeline li")
        assert stages.count() >= 4
        for i in range(stages.count()):
            expect(stages.nth(i)).to_have_attribute("data-state", "done")
            expect(stages.nth(i).locator(".stage-time")).to_contain_text(" s")
        # the 3D viewer: a drawn, vertex-coloured mesh that moves while it plays
        viewer = page.locator("#viewer")
        expect(viewer).to_have_attribute("data-loaded", "yes", timeout=30_000)
        assert float(viewer.get_attribute("data-duration") or 0) > 0.5
        a = canvas_stats(d, frames(d))
        page.wait_for_timeout(400)
        b = canvas_stats(d, frames(d))
        assert a["drawn"] > 0.03 * a["total"], a  # the mesh covers part of the view
        assert a["colourful"] > 0.01 * a["total"], a  # vertex colours, not grey shading
        assert a["hash"] != b["hash"], "the animation does not move"
        n = frames(d)
        page.click("#viewer-play")
        expect(page.locator("#viewer-play")).to_have_text("Play")
        c = canvas_stats(d, n)  # the frame drawn as it paused
        drawn = frames(d)
        page.wait_for_timeout(300)
        assert frames(d) == drawn, "paused, yet it draws"  # drawn on demand only
        assert canvas_stats(d)["hash"] == c["hash"], "paused, yet it moves"
        page.fill("#viewer-scrub", "0.5")  # scrubbing shows another pose
        expect(page.locator("#viewer-time")).not_to_have_text(re.compile(r"^0\.00 "))
        assert canvas_stats(d, drawn)["hash"] != c["hash"]
        # the splats toggle swaps the mesh for frame 0's Gaussians
        page.get_by_label("Gaussian splats (frame 0)").check()
        expect(viewer).to_have_attribute("data-splats", "loaded", timeout=30_000)
        page.wait_for_timeout(300)
        s = canvas_stats(d, frames(d))  # drawn continuously while splats show (sorting)
        assert s["drawn"] > 0.01 * s["total"] and s["hash"] != c["hash"], s
        viewer.screenshot(path=str(d.shots / "viewer-splats.png"))
        page.get_by_label("Gaussian splats (frame 0)").uncheck()
        page.click("#viewer-play")
        # preview.mp4 plays from its signed URL; the upload shows beside it
        page.wait_for_function("() => document.getElementById('preview-video').readyState >= 2")
        expect(page.locator("#input-figure")).to_be_visible()
        # downloads: USD and GLB, the real files
        for output, magic in (("usdc", b"PXR-USDC"), ("glb", b"glTF")):
            with page.expect_download() as info:
                page.click(f'a.download[data-output="{output}"]')
            saved = tmp_path / f"download.{output}"
            info.value.save_as(saved)
            assert saved.read_bytes()[: len(magic)] == magic
            assert info.value.suggested_filename.endswith(f"result.{output}")
        sizes = page.locator("#files td.size").all_inner_texts()
        assert len(sizes) >= 4 and all(re.match(r"^[\d.]+ (B|KiB|MiB)$", s) for s in sizes)
        page.click("#viewer-play")  # paused, so the screenshots hold still
        screenshots(d, "finished")
        # the job's own URL survives a reload
        page.reload()
        expect(page.locator("#job-state")).to_have_text("succeeded")
        page.click("a.back")
        row = page.locator(f'tr[data-job-id="{job_id}"]')
        expect(row.locator(".state")).to_have_text("succeeded")
        expect(row.locator(".pct")).to_have_text(" 100%")
        expect(row.locator("a.download")).to_be_visible()
        screenshots(d, "list")
        # favicon: no 404
        assert page.request.get(f"{d.url}/favicon.ico").status == 200


def test_dashboard_cancel_failure_delete_and_a_wrong_key(
    stack: Stack, videos: dict[str, Path], tmp_path: Path
) -> None:
    """A wrong key is refused; a long job is cancelled from its page; a failed job shows
    its message in words and is deleted; the state filter lists only what it names."""
    with dashboard(stack, tmp_path, DM4D_STUB_FAIL_SEED=FAIL_SEED) as d:
        page, expect = d.page, d.expect
        d.guard.allowed = ["401 (Unauthorized)", "HTTP 401 GET"]  # the refused key only
        page.goto(f"{d.url}/dashboard")
        expect(page.locator("#status")).to_contain_text("sign in")
        page.keyboard.press("Tab")  # the keyboard's first stop: the skip link, shown
        expect(page.locator("a.skip")).to_be_focused()
        skip = page.locator("a.skip").bounding_box()
        assert skip is not None and skip["x"] >= 0
        page.get_by_label("API key").fill("not-a-key-000000000000")
        page.click("#sign-in-button")
        expect(page.locator("#status")).to_contain_text("key refused")
        expect(page.locator("#api-key")).to_have_attribute("aria-invalid", "true")
        assert page.evaluate("() => localStorage.getItem('dm4d.key')") is None
        assert len(d.guard.problems) >= 1  # the refusal was a real 401
        page.fill("#api-key", ALICE)
        page.click("#sign-in-button")
        expect(page.locator("#status")).to_contain_text("0 job(s)")
        d.guard.allowed = []
        d.guard.problems.clear()
        # a long job: running (screenshots), then cancelled from its page
        long_id = upload(d, videos["good"], dynamic_steps="5000", name="long one")
        expect(page.locator("#job-state")).to_have_text("running", timeout=30_000)
        chart = page.locator('.chart[data-chart-stage="dynamic"]')
        expect(chart).to_have_attribute("data-points", re.compile(r"^\d\d+$"), timeout=30_000)
        screenshots(d, "running")
        # a dropped connection: it reconnects after the last event it saw, nothing twice
        opened: list[str] = []  # the websockets the page opens from here on
        page.on("websocket", lambda ws: opened.append(ws.url))
        page.evaluate(f"() => sockets.get('{long_id}').ws.close(3001)")
        expect(page.locator("#job-state")).to_have_text("running")
        page.wait_for_function(
            "() => sockets.size === 1 && [...sockets.values()][0].ws.readyState === 1"
        )
        assert len(opened) == 1 and re.search(r"after=\d+-\d+&", opened[0]), opened
        assert "after=0-0" not in opened[0]
        before = int(chart.get_attribute("data-points") or 0)
        page.wait_for_function(
            "n => +document.querySelector('.chart[data-chart-stage=\"dynamic\"]')"
            ".dataset.points > n + 3",
            arg=before,
        )
        steps = page.evaluate("() => view.charts.dynamic.data[0]")
        assert steps == sorted(set(steps)), "a point came twice or out of order"
        page.click("#job-cancel")
        expect(page.locator("#job-state")).to_have_text("canceled", timeout=20_000)
        expect(page.locator('#timeline li[data-stage="dynamic"]')).to_have_attribute(
            "data-state", "canceled"
        )
        expect(page.locator("#job-retry")).to_be_visible()
        # the form checks before it uploads: a missing file, an option past its limit
        page.click("a.back")
        posts: list[str] = []
        page.on("request", lambda r: r.method == "POST" and posts.append(r.url))
        page.click("#submit")
        assert page.evaluate("() => document.getElementById('file').validationMessage")
        # a dropped file, then a value past the schema's limit
        drop_file(d, videos["good"], "dropped.mp4")
        expect(page.locator("#drop-help")).to_contain_text("dropped.mp4")
        page.get_by_label("n frames").fill("9999")
        page.click("#submit")
        assert not page.evaluate("() => document.getElementById('n_frames').validity.valid")
        assert posts == [] and page.url == f"{d.url}/dashboard"
        page.get_by_label("n frames").fill("")
        # a job that fails: its message and detail, in words
        fail_id = upload(d, None, seed=FAIL_SEED, name="will fail")
        expect(page.locator("#job-state")).to_have_text("failed", timeout=30_000)
        expect(page.locator("#job-error-message")).to_contain_text("no foreground object")
        expect(page.locator("#job-error-detail")).to_contain_text(
            "Failed in the preprocess stage (code no_foreground)."
        )
        page.click("#job-delete")
        page.wait_for_url(f"{d.url}/dashboard")
        expect(page.locator(f'tr[data-job-id="{long_id}"] .state')).to_have_text("canceled")
        expect(page.locator(f'tr[data-job-id="{fail_id}"]')).to_have_count(0)
        page.select_option("#state-filter", "failed")
        expect(page.locator("#empty")).to_be_visible()
        page.select_option("#state-filter", "canceled")
        expect(page.locator("#jobs tbody tr")).to_have_count(1)
    assert posts == [f"{d.url}/v1/jobs"]  # the failing job only: the checks sent nothing
    with stack.client() as c:
        assert c.get(f"/v1/jobs/{fail_id}").status_code == 404
        assert c.get(f"/v1/jobs/{long_id}").json()["state"] == "canceled"


def test_dashboard_draws_a_prompt_box_on_the_first_frame(
    stack: Stack, videos: dict[str, Path], tmp_path: Path
) -> None:
    """The chosen video's first frame appears on a canvas; a drag on it fills the box in
    source pixels, and the job is created with that box."""
    with dashboard(stack, tmp_path) as d:
        page = d.page
        page.goto(f"{d.url}/#key={ALICE}")
        page.set_input_files("#file", str(videos["good"]))  # 64x48
        canvas = page.locator("#first-frame")
        d.expect(canvas).to_have_attribute("data-source-size", "64x48", timeout=15_000)
        d.expect(page.locator("#prompt")).to_be_visible()
        # the frame is drawn: the clip is white with a red disc in the middle
        centre = page.evaluate(
            "() => Array.from(document.getElementById('first-frame')"
            ".getContext('2d').getImageData(32, 24, 1, 1).data)"
        )
        corner = page.evaluate(
            "() => Array.from(document.getElementById('first-frame')"
            ".getContext('2d').getImageData(2, 2, 1, 1).data)"
        )
        assert centre[0] > 150 and centre[1] < 120, centre
        assert min(corner[:3]) > 220, corner
        bb = canvas.bounding_box()
        assert bb is not None
        sx, sy = bb["width"] / 64, bb["height"] / 48
        page.mouse.move(bb["x"] + 10.2 * sx, bb["y"] + 8.2 * sy)
        page.mouse.down()
        page.mouse.move(bb["x"] + 30 * sx, bb["y"] + 20 * sy)
        page.mouse.move(bb["x"] + 49.6 * sx, bb["y"] + 39.6 * sy)
        page.mouse.up()
        box = [int(v) for v in page.input_value("#box").split(",")]
        assert all(abs(a - b) <= 1 for a, b in zip(box, [10, 8, 50, 40], strict=True)), box
        # a short job: the box is what is tested here
        upload(d, None, refine_steps="3", dynamic_steps="20")
        d.expect(page.locator("#job-state")).to_have_text("succeeded", timeout=30_000)
    with stack.client() as c:
        (job,) = c.get("/v1/jobs").json()["items"]
    assert job["options"]["box"] == box
