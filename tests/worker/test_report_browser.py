"""report.html in a real browser (Debian's Chromium through Playwright, JavaScript on):
opened from file:// it shows the ablation table and the charts (as many rows, bars and
curves as the input has), logs no console error and makes no request at all besides the
file itself (every other request is routed, aborted and fails the test). A hostile item
name stays text and runs nothing.

The screenshot of a realistic 4-scene x 3-variant batch (made-up numbers, the shape of a
real one) goes to ``<tmp_path>/report.png``; with ``DM4D_UPDATE_DOCS_IMAGES=1`` it is also
copied to docs/images/report.png (shown in docs/evaluation.md)."""

from __future__ import annotations

import io
import math
import os
import random
import shutil
from pathlib import Path
from typing import Any

import pytest

from worker import report as rp

pytestmark = pytest.mark.browser
CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
DOCS_IMAGE = Path(__file__).resolve().parents[2] / "docs" / "images" / "report.png"
SCENES = ("bend", "limb", "twist", "swing")
SKINNING = ("lbs", "dqs", "hybrid")
STAGES = {  # seconds and peak RSS of a preview run on 2 CPU cores, roughly
    "preprocess": (4.0, 900.0),
    "coarse": (22.0, 1400.0),
    "refine": (61.0, 2100.0),
    "tracks": (9.0, 1300.0),
    "dynamic": (94.0, 2300.0),
    "export": (7.0, 1600.0),
    "evaluate": (5.0, 1200.0),
}
# (reference PSNR, motion fidelity) offsets by skinning: LBS collapses on the twist
EFFECT = {"lbs": (-0.6, -0.08), "dqs": (0.2, 0.0), "hybrid": (0.3, 0.01)}


def thumb_png(scene: str, view: int) -> bytes:
    """A stand-in render: the scene's colour, narrower as the view turns."""
    from PIL import Image, ImageDraw

    colour = {"bend": (214, 96, 77), "limb": (67, 147, 195), "twist": (90, 174, 97)}.get(
        scene, (153, 112, 171)
    )
    img = Image.new("RGBA", (64, 64), (255, 255, 255, 0))
    d = ImageDraw.Draw(img)
    half = (18, 10, 18, 10, 18)[view]
    d.rounded_rectangle((32 - half, 8, 32 + half, 56), radius=8, fill=(*colour, 255))
    buf = io.BytesIO()
    img.save(buf, "PNG")
    return buf.getvalue()


def realistic_batch() -> tuple[dict[str, Any], list[dict[str, Any]]]:
    rng = random.Random(17)
    batch = {
        "id": "b_4f9c2e1a7d",
        "name": "skinning ablation (synthetic scenes, preview preset)",
        "layout": "synth",
        "vary": {"dynamic.skinning": list(SKINNING)},
        "options": {"preset": "preview", "preprocess.n_frames": 16},
        "created_at": "2026-12-22T07:12:03Z",
        "finished_at": "2026-12-22T08:31:47Z",
    }
    items = []
    for s, scene in enumerate(SCENES):
        base = 29.5 - 1.2 * s + rng.uniform(-0.3, 0.3)
        for skin in SKINNING:
            dpsnr, dmotion = EFFECT[skin]
            twist = scene == "twist" and skin == "lbs"
            psnr = base + dpsnr - (1.4 if twist else 0.0)
            frames = [
                psnr + 0.8 * math.cos(f / 3 + s) - 0.05 * f + rng.uniform(-0.2, 0.2)
                for f in range(16)
            ]
            m = {
                "ref_psnr": psnr,
                "ref_ssim": 0.962 - 0.006 * s + rng.uniform(-0.003, 0.003) - 0.01 * twist,
                "ref_mask_iou": 0.975 - 0.004 * s + rng.uniform(-0.004, 0.004),
                "test_psnr": psnr - 8.5 + rng.uniform(-0.6, 0.6),
                "test_ssim": 0.88 - 0.01 * s + rng.uniform(-0.01, 0.01),
                "test_mask_iou": 0.86 - 0.015 * s + rng.uniform(-0.02, 0.02),
                "chamfer": 0.0062 + 0.0011 * s + rng.uniform(0, 0.0008) + 0.003 * twist,
                "normal_consistency": 0.91 - 0.01 * s + rng.uniform(-0.01, 0.01),
                "motion_fidelity": 0.9 + dmotion - 0.02 * s - 0.2 * twist,
                "temporal_smoothness": 0.0018 + rng.uniform(0, 0.0006),
                "lpips": None,
                "clip": None,
                "fvd": None,
            }
            stages = {
                name: {
                    "seconds": sec * rng.uniform(0.9, 1.15),
                    "peak_rss_mb": rss * rng.uniform(0.95, 1.05),
                    "peak_cuda_mb": None,
                }
                for name, (sec, rss) in STAGES.items()
            }
            items.append(
                {
                    "item": scene,
                    "variant": {"dynamic.skinning": skin},
                    "job_id": f"j_{scene}_{skin}",
                    "state": "succeeded",
                    "error": None,
                    "metrics": {
                        "version": 1,
                        "metrics": m,
                        "absent": {
                            "lpips": "no LPIPS weights registered",
                            "clip": "no CLIP weights registered",
                            "fvd": "no FVD (I3D) weights registered",
                        },
                        "per_frame": {
                            "ref_psnr": frames,
                            "chamfer": [
                                m["chamfer"] * (1 + 0.3 * math.sin(f / 2)) for f in range(16)
                            ],
                        },
                        "per_view": {},
                        "stages": stages,
                        "thumbnails": {
                            "ref": "evaluate/thumb_ref.png",
                            **{f"eval_{k}": f"evaluate/thumb_eval_{k}.png" for k in range(4)},
                        },
                    },
                }
            )
    return batch, items


def thumbs(job_id: str, rel: str) -> bytes:
    view = 0 if rel.endswith("ref.png") else int(rel[-5]) + 1
    return thumb_png(job_id.split("_")[1], view)


def open_report(page: Any, path: Path) -> list[str]:
    """Load ``path``; returns every request the page made (others than the file fail)."""
    seen: list[str] = []
    url = path.as_uri()
    page.on("request", lambda r: seen.append(r.url))

    def route(r: Any) -> None:
        if r.request.url == url:
            r.continue_()
        else:
            r.abort()

    page.route("**/*", route)
    page.goto(url)
    page.wait_for_load_state("load")
    return seen


@pytest.fixture
def browser() -> Any:
    if not Path(CHROMIUM).exists() and shutil.which("chromium") is None:
        pytest.skip("needs Chromium")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


def watch(page: Any) -> list[str]:
    problems: list[str] = []
    page.on("console", lambda m: m.type in ("error", "warning") and problems.append(m.text))
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.on("dialog", lambda d: (problems.append(f"dialog: {d.message}"), d.dismiss()))
    return problems


def test_report_in_chromium(browser: Any, tmp_path: Path):
    batch, items = realistic_batch()
    report = rp.write_report(batch, items, tmp_path / "out", thumbs)
    page = browser.new_page(viewport={"width": 1280, "height": 900}, java_script_enabled=True)
    problems = watch(page)
    requests = open_report(page, tmp_path / "out" / "report.html")

    assert page.locator("table").first.locator("caption").inner_text().startswith("Ablation")
    assert page.locator("tr.variant").count() == 3
    assert page.locator("tr.item").count() == 12
    shown = [m for m in rp.METRICS if m.key not in report["absent"]]
    assert page.locator("figure.chart").count() == len(shown)
    assert page.locator("rect.bar").count() == 3 * len(shown)
    assert page.locator("polyline.curve").count() == 3 * 2  # ref_psnr and chamfer
    assert page.locator("td.best").count() == sum(len(v) for v in report["best"].values())
    assert page.locator("img").count() == 12 * 5
    # each image decoded (a data: URI that failed would have naturalWidth 0)
    widths = page.eval_on_selector_all("img", "els => els.map(e => e.naturalWidth)")
    assert set(widths) == {64}
    # the charts have a size on the page (the SVG rendered)
    box = page.locator("figure.chart svg").first.bounding_box()
    assert box and box["width"] > 100 and box["height"] > 50
    assert page.locator("text=no LPIPS weights registered").count() >= 1
    # no sideways scroll of the page itself at a desktop width
    assert page.evaluate("document.documentElement.scrollWidth <= innerWidth")
    shot = tmp_path / "report.png"
    page.screenshot(path=str(shot), full_page=True)
    assert not problems, problems
    assert requests == [(tmp_path / "out" / "report.html").as_uri()], requests
    if os.environ.get("DM4D_UPDATE_DOCS_IMAGES") == "1":
        shutil.copyfile(shot, DOCS_IMAGE)


def test_hostile_text_stays_text(browser: Any, tmp_path: Path):
    evil = "<script>alert(1)</script>"
    batch = {"id": "b1", "name": evil, "vary": {"skinning": [evil, "dqs"]}, "options": {}}
    _, items = realistic_batch()
    items = items[:2]
    items[0] |= {"item": evil, "variant": {"skinning": evil}}
    items[1] |= {
        "item": '"><img src=x onerror=alert(2)>',
        "variant": {"skinning": "dqs"},
        "state": "failed",
        "error": "<b onmouseover=alert(3)>x</b>",
        "metrics": None,
    }
    rp.write_report(batch, items, tmp_path, thumbs)
    page = browser.new_page(java_script_enabled=True)
    problems = watch(page)
    requests = open_report(page, tmp_path / "report.html")
    assert page.locator("h1").inner_text() == f"Batch evaluation: {evil}"
    assert page.locator("tr.item th").first.inner_text() == evil
    assert page.locator("script").count() == 0
    assert page.locator("img[onerror]").count() == 0 and page.locator("b").count() == 0
    page.locator("tr.item").nth(1).hover()
    assert not problems, problems
    assert requests == [(tmp_path / "report.html").as_uri()], requests
