"""worker.report on hand-made items: the numbers (means, sample std, n), best-marking by
each metric's direction, absent metrics with their reasons (never 0), failed items, the
CSV files read back with the csv module, report.json's shape, and escaping in the page."""

from __future__ import annotations

import csv
import io
import json
import math
import re
import statistics
from pathlib import Path
from typing import Any

import pytest

from worker import report as rp

ABSENT_LEARNED = "no LPIPS/CLIP/FVD weights registered"


def metrics(
    psnr: float,
    chamfer: float | None = 0.01,
    seconds: tuple[float, ...] = (1.0, 2.0),
    rss: tuple[float | None, ...] = (100.0, 250.0),
    per_frame: list[float] | None = None,
) -> dict[str, Any]:
    m: dict[str, Any] = {
        "ref_psnr": psnr,
        "ref_ssim": 0.9,
        "ref_mask_iou": 0.8,
        "test_psnr": None,
        "test_ssim": None,
        "test_mask_iou": None,
        "chamfer": chamfer,
        "normal_consistency": 0.7,
        "motion_fidelity": 0.6,
        "temporal_smoothness": 0.002,
        "lpips": None,
        "clip": None,
        "fvd": None,
    }
    absent = {k: ABSENT_LEARNED for k in ("lpips", "clip", "fvd")}
    absent |= {k: "no test views in the dataset" for k in ("test_psnr", "test_ssim")}
    if chamfer is None:
        absent["chamfer"] = "no ground-truth meshes"
    stages = {
        name: {"seconds": s, "peak_rss_mb": r, "peak_cuda_mb": None}
        for name, s, r in zip(("preprocess", "dynamic", "evaluate"), seconds, rss)
    }
    return {
        "version": 1,
        "metrics": m,
        "absent": absent,  # test_mask_iou: null without a reason
        "per_frame": {"ref_psnr": per_frame or [psnr, psnr + 1.0]},
        "per_view": {"eval_0": {"psnr": psnr - 3, "ssim": 0.8, "mask_iou": 0.7}},
        "stages": stages,
        "thumbnails": {"ref": "evaluate/thumb_ref.png"},
    }


def item(name: str, variant: dict[str, Any], m: dict | None, state: str = "succeeded", **kw):
    return {
        "item": name,
        "variant": variant,
        "job_id": f"job-{name}-{'-'.join(map(str, variant.values()))}",
        "state": state,
        "error": kw.get("error"),
        "metrics": m,
    }


BATCH = {
    "id": "b123",
    "name": "skinning ablation",
    "layout": "synth",
    "vary": {"dynamic.skinning": ["lbs", "dqs"]},
    "options": {"preset": "preview", "refine.steps": 50},
    "created_at": "2026-12-22T07:00:00Z",
    "finished_at": "2026-12-22T07:30:00Z",
}


def sample_items() -> list[dict[str, Any]]:
    lbs, dqs = {"dynamic.skinning": "lbs"}, {"dynamic.skinning": "dqs"}
    return [
        item("bend", lbs, metrics(20.0, 0.03, per_frame=[20.0, 21.0, 22.0])),
        item("twist", lbs, metrics(24.0, 0.01, per_frame=[24.0, 25.0])),
        item("limb", lbs, metrics(28.0, None)),
        item("bend", dqs, metrics(30.0, 0.025, seconds=(3.0,), rss=(None,))),
        item("twist", dqs, None, state="failed", error="dynamic_failed: NaN in the loss"),
        item("limb", dqs, None, state="canceled"),
    ]


@pytest.fixture
def written(tmp_path: Path) -> tuple[dict[str, Any], Path]:
    return rp.write_report(BATCH, sample_items(), tmp_path), tmp_path


def test_means_std_and_n_over_the_items_that_have_the_metric(written):
    report, _ = written
    lbs, dqs = report["ablation"]
    assert [lbs["label"], dqs["label"]] == ["dynamic.skinning=lbs", "dynamic.skinning=dqs"]
    assert (lbs["items"], lbs["succeeded"], lbs["failed"]) == (3, 3, 0)
    assert (dqs["items"], dqs["succeeded"], dqs["failed"]) == (3, 1, 2)
    psnr = lbs["metrics"]["ref_psnr"]
    assert psnr["mean"] == pytest.approx(24.0) and psnr["n"] == 3
    assert psnr["std"] == pytest.approx(4.0)  # sample std of 20, 24, 28
    assert psnr["std"] == pytest.approx(statistics.stdev([20.0, 24.0, 28.0]))
    ch = lbs["metrics"]["chamfer"]  # limb has no meshes: two values only
    assert (ch["mean"], ch["n"]) == (pytest.approx(0.02), 2)
    assert ch["std"] == pytest.approx(math.sqrt(2) * 0.01)
    one = dqs["metrics"]["ref_psnr"]  # a single value: no std, not a made-up 0
    assert (one["mean"], one["std"], one["n"]) == (30.0, None, 1)
    # time = the sum of the stages' seconds, memory = the peak over the stages
    assert lbs["metrics"]["seconds"]["mean"] == pytest.approx(3.0)
    assert lbs["metrics"]["peak_rss_mb"]["mean"] == pytest.approx(250.0)
    assert dqs["metrics"]["seconds"]["mean"] == pytest.approx(3.0)


def test_best_follows_each_metrics_direction(written):
    report, _ = written
    lbs, dqs = report["ablation"]
    assert dqs["metrics"]["ref_psnr"]["best"] and not lbs["metrics"]["ref_psnr"]["best"]  # higher
    assert lbs["metrics"]["chamfer"]["best"] and not dqs["metrics"]["chamfer"]["best"]  # lower
    # a tie marks both; a column only one variant has is not marked
    assert lbs["metrics"]["ref_ssim"]["best"] and dqs["metrics"]["ref_ssim"]["best"]
    assert report["best"]["ref_psnr"] == ["dynamic.skinning=dqs"]
    assert report["best"]["chamfer"] == ["dynamic.skinning=lbs"]
    assert report["best"]["seconds"] == ["dynamic.skinning=lbs", "dynamic.skinning=dqs"]
    # dqs has no memory measured: lbs's is the only value, and best needs two
    assert dqs["metrics"]["peak_rss_mb"]["mean"] is None
    assert "peak_rss_mb" not in report["best"] and not lbs["metrics"]["peak_rss_mb"]["best"]


def test_absent_metrics_keep_their_reason_and_are_never_zero(written):
    report, _ = written
    lbs, dqs = report["ablation"]
    for key in ("lpips", "clip", "fvd"):
        cell = lbs["metrics"][key]
        assert (cell["mean"], cell["std"], cell["n"]) == (None, None, 0)
        assert cell["absent"] == ABSENT_LEARNED
        assert report["absent"][key] == ABSENT_LEARNED
    assert report["absent"]["test_mask_iou"] == "null in metrics.json (no reason given)"
    assert report["absent"]["peak_cuda_mb"].startswith("no CUDA memory")
    assert "ref_psnr" not in report["absent"]
    limb = next(r for r in report["items"] if r["item"] == "limb" and r["state"] == "succeeded")
    assert limb["metrics"]["chamfer"] is None
    assert limb["absent"]["chamfer"] == "no ground-truth meshes"
    assert (
        dqs["metrics"]["peak_rss_mb"]["absent"] == "memory not measured; item failed; item canceled"
    )


def test_failed_items_are_listed_and_count_in_no_mean(written):
    report, _ = written
    assert report["counts"] == {"succeeded": 4, "failed": 1, "canceled": 1}
    assert [(f["item"], f["state"], f["error"]) for f in report["failed"]] == [
        ("twist", "failed", "dynamic_failed: NaN in the loss"),
        ("limb", "canceled", None),
    ]
    twist = next(r for r in report["items"] if r["item"] == "twist" and r["state"] == "failed")
    assert all(v is None for v in twist["metrics"].values())
    assert twist["absent"]["ref_psnr"] == "item failed"


def test_per_frame_means_per_variant_over_ragged_items(written):
    report, _ = written
    curves = report["per_frame"]["ref_psnr"]
    assert [c["variant"] for c in curves] == ["dynamic.skinning=lbs", "dynamic.skinning=dqs"]
    # lbs: bend [20, 21, 22], twist [24, 25], limb [28, 29]
    assert curves[0]["mean"] == pytest.approx([24.0, 25.0, 22.0])
    assert curves[0]["n"] == [3, 3, 1]
    assert curves[1]["mean"] == pytest.approx([30.0, 31.0])


def test_report_json_shape(written):
    report, out = written
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk == json.loads(json.dumps(report))
    assert set(on_disk) == {
        "version",
        "generated_at",
        "batch",
        "metrics",
        "counts",
        "variants",
        "ablation",
        "best",
        "absent",
        "items",
        "failed",
        "per_frame",
        "files",
    }
    assert on_disk["version"] == 1
    assert on_disk["batch"]["id"] == "b123" and on_disk["batch"]["vary"] == BATCH["vary"]
    keys = [m["key"] for m in on_disk["metrics"]]
    assert keys == [m.key for m in rp.METRICS] and len(set(keys)) == len(keys)
    direction = {m["key"]: m["direction"] for m in on_disk["metrics"]}
    for k in ("ref_psnr", "ref_ssim", "ref_mask_iou", "normal_consistency", "motion_fidelity"):
        assert direction[k] == "higher"
    for k in ("chamfer", "temporal_smoothness", "lpips", "fvd", "seconds", "peak_rss_mb"):
        assert direction[k] == "lower"
    assert direction["clip"] == "higher"
    for row in on_disk["ablation"]:
        assert set(row) == {"variant", "label", "items", "succeeded", "failed", "states", "metrics"}
        assert set(row["metrics"]) == set(keys)
        for cell in row["metrics"].values():
            assert {"mean", "std", "n", "best"} <= set(cell)
            assert ("absent" in cell) == (cell["mean"] is None)
    for r in on_disk["items"]:
        assert set(r["metrics"]) == set(keys)
    assert set(on_disk["files"].values()) == {p.name for p in out.iterdir()}


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def test_items_csv_round_trip(written):
    report, out = written
    rows = read_csv(out / "report.csv")
    assert len(rows) == 6
    first = rows[0]
    assert first["item"] == "bend" and first["variant"] == "dynamic.skinning=lbs"
    assert first["variant.dynamic.skinning"] == "lbs"
    assert float(first["ref_psnr"]) == 20.0 and float(first["chamfer"]) == 0.03
    assert first["lpips"] == "" and first["test_psnr"] == ""  # absent: an empty cell, not 0
    assert float(first["seconds"]) == 3.0 and float(first["seconds.dynamic"]) == 2.0
    failed = rows[4]
    assert (failed["state"], failed["error"], failed["ref_psnr"]) == (
        "failed",
        "dynamic_failed: NaN in the loss",
        "",
    )
    # every number reads back exactly
    for r, src in zip(rows, report["items"]):
        for m in rp.METRICS:
            v = src["metrics"][m.key]
            assert (r[m.key] == "") if v is None else (float(r[m.key]) == v)


def test_ablation_csv_round_trip(written):
    report, out = written
    rows = read_csv(out / "report_ablation.csv")
    assert [r["variant"] for r in rows] == ["dynamic.skinning=lbs", "dynamic.skinning=dqs"]
    lbs, dqs = rows
    assert float(lbs["ref_psnr.mean"]) == 24.0 and float(lbs["ref_psnr.std"]) == 4.0
    assert lbs["ref_psnr.n"] == "3" and lbs["ref_psnr.best"] == "0"
    assert dqs["ref_psnr.best"] == "1" and dqs["ref_psnr.std"] == ""
    assert (dqs["items"], dqs["succeeded"], dqs["failed"]) == ("3", "1", "2")
    assert lbs["lpips.mean"] == "" and lbs["lpips.n"] == "0"


def test_csv_text_that_a_spreadsheet_would_run_is_quoted(tmp_path: Path):
    items = [item('=HYPERLINK("http://x")', {}, metrics(10.0)), item("-2", {}, metrics(11.0))]
    rp.write_report({"id": "b", "vary": {}}, items, tmp_path)
    rows = read_csv(tmp_path / "report.csv")
    assert rows[0]["item"] == '\'=HYPERLINK("http://x")' and rows[1]["item"] == "'-2"
    assert rows[0]["variant"] == "default"


def test_variant_order_is_the_vary_order_not_the_items(tmp_path: Path):
    batch = {"id": "b", "vary": {"a": [2, 1], "b": ["y", "x"]}}
    combos = [{"a": a, "b": b} for a in (1, 2) for b in ("x", "y")]
    items = [item(f"s{i}", c, metrics(float(i))) for i, c in enumerate(combos)]
    report = rp.build_report(batch, items)
    assert report["variants"] == ["a=2, b=y", "a=2, b=x", "a=1, b=y", "a=1, b=x"]
    # a variant the batch never named (a key resolved by the server): the items' order
    items[0]["variant"] = {"dynamic.a": 1, "b": "x"}
    assert rp.build_report(batch, items)["variants"][0] == "dynamic.a=1, b=x"


def test_non_numbers_are_absent_not_numbers():
    m = metrics(20.0)
    m["metrics"]["ref_ssim"] = float("nan")
    m["metrics"]["ref_mask_iou"] = True
    m["metrics"]["chamfer"] = "0.1"
    values, absent = rp.item_values(item("x", {}, m))
    assert values["ref_ssim"] is None and values["ref_mask_iou"] is None
    assert values["chamfer"] is None and "not a finite number" in absent["chamfer"]
    assert rp.stats([]) == {"mean": None, "std": None, "n": 0}
    assert rp.stats([1.0, 2.0, 3.0, 4.0]) == {
        "mean": 2.5,
        "std": pytest.approx(statistics.stdev([1.0, 2.0, 3.0, 4.0])),
        "n": 4,
    }


def test_html_escapes_user_text_and_loads_nothing(tmp_path: Path):
    evil = "<script>alert(1)</script>"
    batch = {
        "id": "b\"'><img src=x onerror=alert(2)>",
        "name": evil,
        "vary": {"x": [evil, "ok"]},
        "options": {"name": "</style><script>alert(3)</script>"},
    }
    items = [
        item(evil, {"x": evil}, metrics(20.0)),
        item("a&b", {"x": "ok"}, None, state="failed", error=f"bad {evil}"),
    ]
    png = b"\x89PNG\r\n\x1a\n" + b"\0" * 16
    page = (
        rp.write_report(batch, items, tmp_path, lambda job, rel: png)
        and (tmp_path / "report.html").read_text()
    )
    assert "<script" not in page.lower()
    assert "onerror=alert" not in page.replace("onerror=alert(2)&gt;", "")
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert "a&amp;b" in page
    assert "default-src 'none'" in page
    # nothing that would fetch: no http(s) URL in a src/href, images are data: URIs only
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:|//)""", page)
    assert re.findall(r'src="([a-z]+):', page) == ["data"]


def test_html_counts_match_the_input(written):
    report, out = written
    page = (out / "report.html").read_text()
    shown = [m for m in rp.METRICS if m.key not in report["absent"]]
    assert page.count("<tr class=variant>") == 2
    assert page.count("<tr class=item>") == 6
    bars = sum(
        1 for m in shown for r in report["ablation"] if r["metrics"][m.key]["mean"] is not None
    )
    assert page.count('<rect class="bar"') == bars
    assert page.count('<figure class="chart"') == len(shown)
    assert page.count('<polyline class="curve"') == 2
    assert page.count("<td class=best>") == sum(len(v) for v in report["best"].values())
    assert page.count("<td class=absent") > 0 and ">0.0000<" not in page
    assert "no ground-truth meshes" in page  # the reason is on the page


def test_thumbnails_are_embedded_only_when_they_are_images(tmp_path: Path):
    png = b"\x89PNG\r\n\x1a\n" + b"\1" * 8
    calls: list[tuple[str, str]] = []

    def thumbs(job: str, rel: str) -> bytes | None:
        calls.append((job, rel))
        return png if job.endswith("lbs") else b"<svg onload=alert(1)>"

    rp.write_report(BATCH, sample_items(), tmp_path, thumbs)
    page = (tmp_path / "report.html").read_text()
    assert ("job-bend-lbs", "evaluate/thumb_ref.png") in calls
    assert page.count('src="data:image/png;base64,') == 3  # the lbs items; dqs gave no image
    assert "onload" not in page
    rp.write_report(BATCH, sample_items(), tmp_path)
    assert "data:image" not in (tmp_path / "report.html").read_text()


def test_rewriting_replaces_the_files_whole(tmp_path: Path):
    rp.write_report(BATCH, sample_items(), tmp_path)
    rp.write_report(BATCH, sample_items()[:2], tmp_path)
    assert len(read_csv(tmp_path / "report.csv")) == 2
    assert not [p for p in tmp_path.iterdir() if ".partial" in p.name]
    assert io.StringIO((tmp_path / "report.json").read_text()).read().startswith("{")
