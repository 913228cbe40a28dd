"""The dashboard in a real browser (Debian's chromium through Playwright): upload a video,
watch it progress over the websocket, see it succeed, cancel another."""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from svc_stack import ALICE, Stack

pytestmark = [pytest.mark.redis, pytest.mark.browser]
CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


@contextlib.contextmanager
def browser_page(stack: Stack) -> Iterator[tuple[Any, Any]]:
    """(playwright.sync_api, a page) in Debian's headless Chromium, with a worker running."""
    if not Path(CHROMIUM).exists() and shutil.which("chromium") is None:
        pytest.skip("needs Chromium")
    sync_api = pytest.importorskip("playwright.sync_api")
    stack.start_worker()
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            yield sync_api, browser.new_page()
        finally:
            browser.close()


def test_dashboard_upload_progress_cancel(stack: Stack, videos: dict[str, Path]) -> None:
    with browser_page(stack) as (sync_api, page):
        page.goto(f"{stack.api.url}/#key={ALICE}")  # / redirects to /dashboard
        assert page.title() == "dm4d — jobs"
        assert "#key" not in page.url  # the key is moved out of the address bar
        page.set_input_files("#file", str(videos["good"]))
        page.fill("#refine_steps", "3")
        page.fill("#dynamic_steps", "20")
        page.fill("#name", "from the browser")
        page.click("#submit")
        row = page.locator("#jobs tbody tr").first
        sync_api.expect(row.locator(".name")).to_have_text("from the browser")
        sync_api.expect(row.locator(".state")).to_have_text("running", timeout=20_000)
        sync_api.expect(row.locator(".state")).to_have_text("succeeded", timeout=30_000)
        sync_api.expect(row.locator(".pct")).to_have_text(" 100%")
        sync_api.expect(row.locator("button.download")).to_be_visible()
        job_id = row.get_attribute("data-job-id")
        # a second, long job: cancel it from the page
        page.fill("#dynamic_steps", "5000")
        page.click("#submit")
        long_row = page.locator("#jobs tbody tr").first
        sync_api.expect(long_row.locator(".state")).to_have_text("running", timeout=20_000)
        long_row.locator("button.cancel").click()
        sync_api.expect(long_row.locator(".state")).to_have_text("canceled", timeout=10_000)
        # the page's key survives a reload (localStorage), and the list comes back
        page.reload()
        sync_api.expect(page.locator(f'tr[data-job-id="{job_id}"] .state')).to_have_text(
            "succeeded"
        )
    with stack.client() as c:
        states = sorted(j["state"] for j in c.get("/v1/jobs").json()["items"])
    assert states == ["canceled", "succeeded"]


def test_dashboard_draws_a_prompt_box_on_the_first_frame(
    stack: Stack, videos: dict[str, Path]
) -> None:
    """The chosen video's first frame appears on a canvas; a drag on it fills the box in
    source pixels, and the job is created with that box."""
    with browser_page(stack) as (sync_api, page):
        page.goto(f"{stack.api.url}/#key={ALICE}")
        page.set_input_files("#file", str(videos["good"]))  # 64x48
        canvas = page.locator("#first-frame")
        sync_api.expect(canvas).to_have_attribute("data-source-size", "64x48", timeout=15_000)
        sync_api.expect(page.locator("#prompt")).to_be_visible()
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
        page.fill("#refine_steps", "3")  # a short job: the box is what is tested here
        page.fill("#dynamic_steps", "20")
        page.click("#submit")
        row = page.locator("#jobs tbody tr").first
        sync_api.expect(row.locator(".state")).to_have_text("succeeded", timeout=30_000)
    with stack.client() as c:
        (job,) = c.get("/v1/jobs").json()["items"]
    assert job["options"]["box"] == box
