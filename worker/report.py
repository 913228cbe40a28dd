"""The report of a batch: ``report.json``, ``report.html``, ``report.csv`` (and
``report_ablation.csv``) from its items' ``evaluate/metrics.json``.

Standard library only: the aggregate step runs in a worker process that must not import
torch or numpy for this. The HTML page loads nothing and runs nothing: CSS inline, charts
drawn here as inline SVG, thumbnails embedded as ``data:`` URIs, every user-given text (item
names, option values, errors) escaped, and a Content-Security-Policy that refuses scripts
and any fetch besides ``data:`` images should escaping ever miss something.

Numbers: an item counts towards a variant's statistics only when it succeeded and the
metric is a finite number; ``std`` is the sample standard deviation (n - 1), ``None`` for
fewer than two values. A metric nobody measured is reported as absent with its reason,
never as 0. The best value of a column is marked only when at least two variants have one.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import itertools
import json
import math
import statistics
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pipeline import fileio

REPORT_VERSION = 1
FILES = {
    "json": "report.json",
    "html": "report.html",
    "csv": "report.csv",
    "ablation_csv": "report_ablation.csv",
}
MAX_THUMB_BYTES = 1 << 20  # a larger "thumbnail" is left out of the page

Thumbs = Callable[[str, str], bytes | None]


@dataclass(frozen=True)
class Metric:
    key: str
    label: str  # in chart captions and lists
    short: str  # in table headers, under the group's name
    group: str
    unit: str
    higher_is_better: bool
    digits: int  # decimals shown in the page (the files keep full precision)

    @property
    def direction(self) -> str:
        return "higher" if self.higher_is_better else "lower"


REF, TEST, GEO, LEARNED, COST = (
    "Reference view",
    "Test views",
    "Geometry and motion",
    "Learned",
    "Cost",
)
# Every column the report knows, in the order it shows them. The first thirteen are the
# evaluate stage's ``metrics`` keys; the last three come from its ``stages`` timings.
METRICS: tuple[Metric, ...] = (
    Metric("ref_psnr", "Reference-view PSNR", "PSNR", REF, "dB", True, 2),
    Metric("ref_ssim", "Reference-view SSIM", "SSIM", REF, "", True, 4),
    Metric("ref_mask_iou", "Reference-view mask IoU", "Mask IoU", REF, "", True, 4),
    Metric("test_psnr", "Test-view PSNR", "PSNR", TEST, "dB", True, 2),
    Metric("test_ssim", "Test-view SSIM", "SSIM", TEST, "", True, 4),
    Metric("test_mask_iou", "Test-view mask IoU", "Mask IoU", TEST, "", True, 4),
    Metric("chamfer", "Chamfer distance", "Chamfer", GEO, "", False, 5),
    Metric("normal_consistency", "Normal consistency", "Normals", GEO, "", True, 4),
    Metric("motion_fidelity", "Surface-motion fidelity", "Motion", GEO, "", True, 4),
    Metric("temporal_smoothness", "Temporal smoothness", "Smoothness", GEO, "", False, 5),
    Metric("lpips", "LPIPS", "LPIPS", LEARNED, "", False, 4),
    Metric("clip", "CLIP similarity", "CLIP", LEARNED, "", True, 4),
    Metric("fvd", "FVD", "FVD", LEARNED, "", False, 1),
    Metric("seconds", "Total time, all stages", "Time", COST, "s", False, 1),
    Metric("peak_rss_mb", "Peak RAM", "RAM", COST, "MB", False, 0),
    Metric("peak_cuda_mb", "Peak GPU memory", "GPU mem.", COST, "MB", False, 0),
)
BY_KEY = {m.key: m for m in METRICS}
COST_KEYS = ("seconds", "peak_rss_mb", "peak_cuda_mb")

# colour-blind-safe (Okabe-Ito, yellow left out for contrast); curves also differ by dash
PALETTE = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#4D4D4D")
DASHES = ("", "6 3", "2 3", "8 3 2 3")


# -- values ---------------------------------------------------------------------------------
def _number(value: Any) -> float | None:
    """A finite float, else None (bools, text, NaN and infinities are not numbers here)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    x = float(value)
    return x if math.isfinite(x) else None


def _mapping(value: Any) -> Mapping[str, Any]:
    return value if isinstance(value, Mapping) else {}


def _error_text(error: Any) -> str | None:
    if error is None:
        return None
    if isinstance(error, Mapping):
        code, message = error.get("code"), error.get("message")
        return ": ".join(str(p) for p in (code, message) if p) or json.dumps(error, default=str)
    return str(error)


def _value_text(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, default=str)


def variant_label(variant: Mapping[str, Any]) -> str:
    """``skinning=lbs, refine.steps=100``; ``default`` for a batch without ``vary``."""
    if not variant:
        return "default"
    return ", ".join(f"{k}={_value_text(v)}" for k, v in variant.items())


def _variant_id(variant: Mapping[str, Any]) -> str:
    return json.dumps(dict(variant), sort_keys=True, default=str)


def item_values(item: Mapping[str, Any]) -> tuple[dict[str, float | None], dict[str, str]]:
    """One item's value of every metric (None where absent) and why each absent one is."""
    values: dict[str, float | None] = {m.key: None for m in METRICS}
    state = str(item.get("state") or "unknown")
    data = item.get("metrics")
    if state != "succeeded":
        return values, {m.key: f"item {state}" for m in METRICS}
    if not isinstance(data, Mapping):
        return values, {m.key: "the item has no metrics.json" for m in METRICS}
    absent: dict[str, str] = {}
    found = _mapping(data.get("metrics"))
    reasons = _mapping(data.get("absent"))
    for m in METRICS:
        if m.key in COST_KEYS:
            continue
        raw = found.get(m.key)
        values[m.key] = _number(raw)
        if values[m.key] is None:
            if m.key in reasons:
                absent[m.key] = str(reasons[m.key])
            elif m.key not in found:
                absent[m.key] = "not in metrics.json"
            elif raw is None:
                absent[m.key] = "null in metrics.json (no reason given)"
            else:
                absent[m.key] = f"not a finite number in metrics.json ({_value_text(raw)[:40]})"
    stages = _mapping(data.get("stages"))
    stage_rows = [s for s in stages.values() if isinstance(s, Mapping)]
    seconds = [x for s in stage_rows if (x := _number(s.get("seconds"))) is not None]
    values["seconds"] = math.fsum(seconds) if seconds else None
    for key, field in (("peak_rss_mb", "peak_rss_mb"), ("peak_cuda_mb", "peak_cuda_mb")):
        peaks = [x for s in stage_rows if (x := _number(s.get(field))) is not None]
        values[key] = max(peaks) if peaks else None
    if values["seconds"] is None:
        absent["seconds"] = "no stage timings in metrics.json"
    if values["peak_rss_mb"] is None:
        absent["peak_rss_mb"] = "memory not measured"
    if values["peak_cuda_mb"] is None:
        absent["peak_cuda_mb"] = "no CUDA memory measured (CPU run)"
    return values, absent


def stats(values: Sequence[float]) -> dict[str, float | int | None]:
    """``{"mean", "std", "n"}`` of finite values; std is the sample one (n - 1)."""
    n = len(values)
    if n == 0:
        return {"mean": None, "std": None, "n": 0}
    mean = math.fsum(values) / n
    std = statistics.stdev(values) if n >= 2 else None
    return {"mean": mean, "std": std, "n": n}


def _variant_order(batch: Mapping[str, Any], items: Sequence[Mapping[str, Any]]) -> list[dict]:
    """The variants in the order the batch gave them (the cartesian product of ``vary``),
    else in the order the items show them."""
    seen: dict[str, dict] = {}
    for it in items:
        v = dict(it.get("variant") or {})
        seen.setdefault(_variant_id(v), v)
    vary = batch.get("vary") or {}
    if isinstance(vary, Mapping) and vary:
        keys = list(vary)
        product = [
            dict(zip(keys, combo)) for combo in itertools.product(*(list(vary[k]) for k in keys))
        ]
        ids = [_variant_id(v) for v in product]
        if set(seen) <= set(ids):
            return product
    return list(seen.values()) or [{}]


def _is_best(value: float, best: float) -> bool:
    return abs(value - best) <= 1e-12 * max(1.0, abs(best))


# -- the report's data ------------------------------------------------------------------
def build_report(batch: Mapping[str, Any], items: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The report.json dict (no files written)."""
    variants = _variant_order(batch, items)
    labels = [variant_label(v) for v in variants]
    index = {_variant_id(v): i for i, v in enumerate(variants)}
    rows: list[dict[str, Any]] = []
    per_variant: list[list[dict[str, Any]]] = [[] for _ in variants]
    for it in items:
        variant = dict(it.get("variant") or {})
        values, absent = item_values(it)
        data = _mapping(it.get("metrics"))
        stages = _mapping(data.get("stages"))
        row = {
            "item": str(it.get("item", "")),
            "variant": variant,
            "variant_label": variant_label(variant),
            "job_id": it.get("job_id"),
            "state": str(it.get("state") or "unknown"),
            "error": _error_text(it.get("error")),
            "metrics": values,
            "absent": absent,
            "stage_seconds": {
                str(s): _number(v.get("seconds"))
                for s, v in stages.items()
                if isinstance(v, Mapping)
            },
            "per_view": dict(_mapping(data.get("per_view"))),
            "thumbnails": dict(_mapping(data.get("thumbnails"))),
        }
        rows.append(row)
        per_variant[index[_variant_id(variant)]].append(row)

    ablation: list[dict[str, Any]] = []
    for variant, label, members in zip(variants, labels, per_variant):
        counts = Counter(r["state"] for r in members)
        cells: dict[str, Any] = {}
        for m in METRICS:
            vals = [r["metrics"][m.key] for r in members if r["metrics"][m.key] is not None]
            cell: dict[str, Any] = {**stats(vals), "best": False}
            if not vals:
                reasons = list(dict.fromkeys(r["absent"].get(m.key, "") for r in members))
                cell["absent"] = "; ".join(r for r in reasons if r) or "no items"
            cells[m.key] = cell
        ablation.append(
            {
                "variant": variant,
                "label": label,
                "items": len(members),
                "succeeded": counts.get("succeeded", 0),
                "failed": len(members) - counts.get("succeeded", 0),
                "states": dict(counts),
                "metrics": cells,
            }
        )
    best: dict[str, list[str]] = {}
    for m in METRICS:
        have = [(row, row["metrics"][m.key]["mean"]) for row in ablation]
        have = [(row, x) for row, x in have if x is not None]
        if len(have) < 2:
            continue
        top = (max if m.higher_is_better else min)(x for _, x in have)
        for row, x in have:
            if _is_best(x, top):
                row["metrics"][m.key]["best"] = True
                best.setdefault(m.key, []).append(row["label"])

    absent_everywhere = {
        m.key: "; ".join(
            dict.fromkeys(r["absent"].get(m.key, "") for r in rows if r["state"] == "succeeded")
        ).strip("; ")
        or "no item succeeded"
        for m in METRICS
        if all(r["metrics"][m.key] is None for r in rows)
    }
    return {
        "version": REPORT_VERSION,
        "generated_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "batch": {
            k: batch.get(k)
            for k in ("id", "name", "layout", "vary", "options", "created_at", "finished_at")
        },
        "metrics": [
            {"key": m.key, "label": m.label, "unit": m.unit, "direction": m.direction}
            for m in METRICS
        ],
        "counts": dict(Counter(r["state"] for r in rows)),
        "variants": labels,
        "ablation": ablation,
        "best": best,
        "absent": absent_everywhere,
        "items": rows,
        "failed": [
            {k: r[k] for k in ("item", "variant_label", "job_id", "state", "error")}
            for r in rows
            if r["state"] != "succeeded"
        ],
        "per_frame": _per_frame(items, variants, labels),
        "files": dict(FILES),
    }


def _per_frame(
    items: Sequence[Mapping[str, Any]], variants: list[dict], labels: list[str]
) -> dict[str, list[dict[str, Any]]]:
    """Per metric, one curve per variant: the mean over its items at each frame index."""
    index = {_variant_id(v): i for i, v in enumerate(variants)}
    series: dict[str, list[list[list[float | None]]]] = {}
    for it in items:
        data = it.get("metrics")
        if it.get("state") != "succeeded" or not isinstance(data, Mapping):
            continue
        frames = data.get("per_frame")
        if not isinstance(frames, Mapping):
            continue
        i = index[_variant_id(dict(it.get("variant") or {}))]
        for key, vals in frames.items():
            if isinstance(vals, list) and vals:
                lists = series.setdefault(str(key), [[] for _ in variants])
                lists[i].append([_number(v) for v in vals])
    known = [m.key for m in METRICS if m.key in series]
    out: dict[str, list[dict[str, Any]]] = {}
    for key in known + sorted(k for k in series if k not in BY_KEY):
        curves = []
        for label, runs in zip(labels, series[key]):
            if not runs:
                continue
            length = max(len(r) for r in runs)
            means: list[float | None] = []
            ns: list[int] = []
            for f in range(length):
                col = [x for r in runs if f < len(r) and (x := r[f]) is not None]
                means.append(math.fsum(col) / len(col) if col else None)
                ns.append(len(col))
            curves.append({"variant": label, "mean": means, "n": ns})
        if curves:
            out[key] = curves
    return out


# -- files ------------------------------------------------------------------------------
def write_report(
    batch: Mapping[str, Any],
    items: Sequence[Mapping[str, Any]],
    out_dir: Path,
    thumbs_root: Thumbs | None = None,
) -> dict[str, Any]:
    """Write report.json, report.html, report.csv and report_ablation.csv into
    ``out_dir`` (each atomically) and return the report.json dict. ``thumbs_root(job_id,
    relpath)`` returns a thumbnail's bytes (or None); without it the page has none."""
    report = build_report(batch, items)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    text = json.dumps(report, indent=1, allow_nan=False, default=str)
    fileio.atomic_write_text(out_dir / FILES["json"], text + "\n")
    fileio.atomic_write_text(out_dir / FILES["csv"], items_csv(report))
    fileio.atomic_write_text(out_dir / FILES["ablation_csv"], ablation_csv(report))
    fileio.atomic_write_text(out_dir / FILES["html"], render_html(report, thumbs_root))
    return report


def _csv_text(value: Any) -> str:
    """A text cell a spreadsheet will not run as a formula (OWASP: a leading quote)."""
    text = "" if value is None else str(value)
    return "'" + text if text[:1] in ("=", "+", "-", "@", "\t", "\r") else text


def _csv_number(value: float | int | None) -> str:
    return "" if value is None else repr(value)


def _vary_keys(report: Mapping[str, Any]) -> list[str]:
    keys: dict[str, None] = {}
    for row in report["ablation"]:
        keys.update(dict.fromkeys(row["variant"]))
    return list(keys)


def _write_csv(header: list[str], rows: Iterable[list[str]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def items_csv(report: Mapping[str, Any]) -> str:
    """One row per item: item, variant, ``variant.<key>`` columns, job, state, error, the
    metrics (empty cell = absent) and ``seconds.<stage>``."""
    vary = _vary_keys(report)
    stage_names: dict[str, None] = {}
    for r in report["items"]:
        stage_names.update(dict.fromkeys(r["stage_seconds"]))
    header = [
        "item",
        "variant",
        *(f"variant.{k}" for k in vary),
        "job_id",
        "state",
        "error",
        *(m.key for m in METRICS),
        *(f"seconds.{s}" for s in stage_names),
    ]
    rows = [
        [
            _csv_text(r["item"]),
            _csv_text(r["variant_label"]),
            *(_csv_text(_value_text(r["variant"][k]) if k in r["variant"] else None) for k in vary),
            _csv_text(r["job_id"]),
            _csv_text(r["state"]),
            _csv_text(r["error"]),
            *(_csv_number(r["metrics"][m.key]) for m in METRICS),
            *(_csv_number(r["stage_seconds"].get(s)) for s in stage_names),
        ]
        for r in report["items"]
    ]
    return _write_csv(header, rows)


def ablation_csv(report: Mapping[str, Any]) -> str:
    """One row per variant: ``<metric>.mean``, ``.std``, ``.n`` and ``.best`` (1 or 0)."""
    vary = _vary_keys(report)
    header = ["variant", *(f"variant.{k}" for k in vary), "items", "succeeded", "failed"]
    for m in METRICS:
        header += [f"{m.key}.mean", f"{m.key}.std", f"{m.key}.n", f"{m.key}.best"]
    rows = []
    for row in report["ablation"]:
        line = [
            _csv_text(row["label"]),
            *(
                _csv_text(_value_text(row["variant"][k]) if k in row["variant"] else None)
                for k in vary
            ),
            str(row["items"]),
            str(row["succeeded"]),
            str(row["failed"]),
        ]
        for m in METRICS:
            c = row["metrics"][m.key]
            line += [
                _csv_number(c["mean"]),
                _csv_number(c["std"]),
                str(c["n"]),
                "1" if c["best"] else "0",
            ]
        rows.append(line)
    return _write_csv(header, rows)


# -- the page ----------------------------------------------------------------------------
def _e(text: Any) -> str:
    return html.escape("" if text is None else str(text), quote=True)


def _fmt(value: float | None, digits: int) -> str:
    return "" if value is None else f"{value:.{digits}f}"


def _head(m: Metric) -> str:
    arrow = "↑" if m.higher_is_better else "↓"
    unit = f" <span class=unit>({_e(m.unit)})</span>" if m.unit else ""
    return (
        f'<th scope=col data-metric="{m.key}" title="{_e(m.label)}">{_e(m.short)}{unit} '
        f"<span aria-hidden=true>{arrow}</span><span class=sr> ({_e(m.group)}), "
        f"{m.direction} is better</span></th>"
    )


def _header(lead: Sequence[str], shown: Sequence[Metric]) -> str:
    """Two header rows: the lead columns (spanning both), the metric groups, the metrics."""
    groups: list[tuple[str, int]] = []
    for m in shown:
        if groups and groups[-1][0] == m.group:
            groups[-1] = (m.group, groups[-1][1] + 1)
        else:
            groups.append((m.group, 1))
    first = "".join(f"<th scope=col rowspan=2 class=text>{_e(c)}</th>" for c in lead)
    first += "".join(f"<th scope=colgroup colspan={n} class=group>{_e(g)}</th>" for g, n in groups)
    return f"<tr>{first}</tr><tr>{''.join(_head(m) for m in shown)}</tr>"


def _colgroups(lead: int, shown: Sequence[Metric]) -> str:
    spans = [len(list(g)) for _, g in itertools.groupby(shown, key=lambda m: m.group)]
    return f"<colgroup span={lead}></colgroup>" + "".join(
        f"<colgroup span={n} class=metric-group></colgroup>" for n in spans
    )


def _vary_cells(variant: Mapping[str, Any], keys: Sequence[str]) -> str:
    if not keys:
        return "<th scope=row>default</th>"
    return "".join(
        f"<th scope=row>{_e(_value_text(variant[k]) if k in variant else '')}</th>" for k in keys
    )


def _absent_cell(reason: str) -> str:
    return (
        f'<td class=absent title="absent: {_e(reason)}"><span aria-hidden=true>—</span>'
        f"<span class=sr>absent: {_e(reason)}</span></td>"
    )


def _shown_metrics(report: Mapping[str, Any]) -> list[Metric]:
    return [m for m in METRICS if m.key not in report["absent"]]


CSS = """
:root{--fg:#1d232a;--muted:#57606a;--bg:#fff;--panel:#f6f8fa;--line:#d0d7de;--best:#e6f4ea;
--accent:#0b5cad;font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif}
*{box-sizing:border-box}
body{margin:0;color:var(--fg);background:var(--bg);line-height:1.45}
main{max-width:1200px;margin:0 auto;padding:24px 20px 48px}
h1{font-size:1.6rem;margin:0 0 4px}h2{font-size:1.2rem;margin:32px 0 8px;
border-bottom:1px solid var(--line);padding-bottom:4px}h3{font-size:1rem;margin:16px 0 6px}
.meta{display:grid;grid-template-columns:max-content 1fr;gap:2px 16px;margin:12px 0;
font-size:.92rem}.meta dt{color:var(--muted)}.meta dd{margin:0;overflow-wrap:anywhere}
code{font-family:ui-monospace,SFMono-Regular,Menlo,monospace;font-size:.88em;
background:var(--panel);padding:1px 4px;border-radius:4px}
.summary{font-size:1rem;margin:8px 0}.summary .bad{color:#b3261e;font-weight:600}
.table-wrap{position:relative;overflow-x:auto;border:1px solid var(--line);border-radius:6px;
margin:8px 0}
th.group{text-align:center;border-bottom:1px solid var(--line)}
colgroup.metric-group{border-left:1px solid var(--line)}
.table-wrap:focus{outline:2px solid var(--accent);outline-offset:2px}
table{border-collapse:collapse;width:100%;font-size:.88rem}
caption{text-align:left;padding:8px 10px;font-weight:600;color:var(--muted)}
th,td{padding:6px 10px;border-top:1px solid var(--line);text-align:right;white-space:nowrap}
thead th{background:var(--panel);vertical-align:bottom;font-weight:600}
th[scope=row],td.text,th.text{text-align:left}
th[scope=row]{white-space:normal;overflow-wrap:anywhere;min-width:5em;max-width:22em}
td{font-variant-numeric:tabular-nums}.unit{color:var(--muted);font-weight:400}
td.best{background:var(--best);font-weight:700}.std,.n{color:var(--muted);font-weight:400}
td.absent{color:var(--muted)}.state-failed,.state-canceled{color:#b3261e;font-weight:600}
.sr{position:absolute;width:1px;height:1px;overflow:hidden;clip:rect(0 0 0 0);
white-space:nowrap}
.note{color:var(--muted);font-size:.85rem;margin:4px 0 0}
.legend{display:flex;flex-wrap:wrap;gap:6px 18px;list-style:none;padding:0;margin:8px 0;
font-size:.9rem}.legend li{display:flex;align-items:center;gap:6px}
.legend svg{flex:none}
.charts{display:grid;grid-template-columns:repeat(auto-fill,minmax(250px,1fr));gap:12px}
.curves{display:grid;grid-template-columns:repeat(auto-fill,minmax(420px,1fr));gap:12px}
figure{margin:0;padding:10px;border:1px solid var(--line);border-radius:6px;
background:var(--bg)}figcaption{font-size:.88rem;font-weight:600;margin-bottom:4px}
figure svg{width:100%;height:auto;display:block}
svg text{font-family:inherit;fill:var(--fg)}svg .axis{stroke:#8c959f;stroke-width:1}
svg .grid{stroke:#e5e8eb;stroke-width:1}svg .whisker{stroke:#1d232a;stroke-width:1.2}
.thumbs{display:grid;grid-template-columns:repeat(auto-fill,minmax(300px,1fr));gap:12px}
.thumbs figure div{display:flex;flex-wrap:wrap;gap:4px}
.thumbs img{width:64px;height:64px;object-fit:contain;background:#fff;
border:1px solid var(--line);border-radius:4px}
ul.failed{padding-left:20px}ul.failed li{margin:4px 0;overflow-wrap:anywhere}
@media (max-width:640px){main{padding:16px 12px}.curves{grid-template-columns:1fr}}
@media print{.table-wrap{overflow:visible}}
"""


def render_html(report: Mapping[str, Any], thumbs_root: Thumbs | None = None) -> str:
    batch = report["batch"]
    title = batch.get("name") or batch.get("id") or "batch"
    shown = _shown_metrics(report)
    parts = [
        "<!doctype html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        # nothing loads and nothing runs, whatever the text holds
        '<meta http-equiv="Content-Security-Policy" content="default-src \'none\'; '
        "img-src data:; style-src 'unsafe-inline'; base-uri 'none'; form-action 'none'\">",
        f"<title>dm4d batch report: {_e(title)}</title>",
        f"<style>{CSS}</style></head><body><main>",
        f"<h1>Batch evaluation: {_e(title)}</h1>",
        _meta(report),
        _summary(report),
        _ablation_table(report, shown),
        _bars(report, shown),
        _curves(report),
        _items_table(report, shown),
        _failed(report),
        _absent(report),
        _thumbnails(report, thumbs_root),
        f"<p class=note>Generated by dm4d at {_e(report['generated_at'])} "
        "(report version {}).</p>".format(report["version"]),
        "</main></body></html>",
    ]
    return "\n".join(p for p in parts if p) + "\n"


def _meta(report: Mapping[str, Any]) -> str:
    b = report["batch"]
    vary = b.get("vary") or {}
    rows = [
        ("Batch", f"<code>{_e(b.get('id'))}</code>"),
        ("Dataset layout", _e(b.get("layout") or "unknown")),
        (
            "Varied",
            ", ".join(
                f"<code>{_e(k)}</code> = "
                + " / ".join(f"<code>{_e(_value_text(v))}</code>" for v in vals)
                for k, vals in vary.items()
            )
            if isinstance(vary, Mapping) and vary
            else "nothing (one variant)",
        ),
        (
            "Options",
            ", ".join(
                f"<code>{_e(k)}={_e(_value_text(v))}</code>"
                for k, v in (b.get("options") or {}).items()
            )
            or "defaults",
        ),
        ("Created", _e(b.get("created_at") or "")),
        ("Finished", _e(b.get("finished_at") or "")),
    ]
    body = "".join(f"<dt>{k}</dt><dd>{v}</dd>" for k, v in rows)
    return f"<dl class=meta>{body}</dl>"


def _summary(report: Mapping[str, Any]) -> str:
    counts = report["counts"]
    total = sum(counts.values())
    ok = counts.get("succeeded", 0)
    others = ", ".join(
        f"<span class=bad>{n} {_e(s)}</span>" for s, n in sorted(counts.items()) if s != "succeeded"
    )
    variants = len(report["ablation"])
    return (
        f"<p class=summary>{total} item{'s' if total != 1 else ''} "
        f"({variants} variant{'s' if variants != 1 else ''}): {ok} succeeded"
        + (f", {others}" if others else "")
        + ".</p>"
    )


def _table(caption: str, cols: str, head: str, body: str, label: str) -> str:
    return (
        f'<div class=table-wrap role=region aria-label="{_e(label)}" tabindex=0>'
        f"<table><caption>{caption}</caption>{cols}<thead>{head}</thead>"
        f"<tbody>{body}</tbody></table></div>"
    )


def _ablation_table(report: Mapping[str, Any], shown: list[Metric]) -> str:
    keys = _vary_keys(report)
    lead = [*(keys or ["Variant"]), "Items"]
    body = []
    for row in report["ablation"]:
        cells = [_vary_cells(row["variant"], keys), f"<td>{row['succeeded']}/{row['items']}</td>"]
        for m in shown:
            c = row["metrics"][m.key]
            if c["mean"] is None:
                cells.append(_absent_cell(c.get("absent", "")))
                continue
            text = _fmt(c["mean"], m.digits)
            if c["std"] is not None:
                text += f" <span class=std>± {_fmt(c['std'], m.digits)}</span>"
            if c["n"] != row["succeeded"]:
                text += f" <span class=n>(n={c['n']})</span>"
            if c["best"]:
                cells.append(
                    f"<td class=best>{text}<span aria-hidden=true> ★</span>"
                    "<span class=sr> (best)</span></td>"
                )
            else:
                cells.append(f"<td>{text}</td>")
        body.append("<tr class=variant>" + "".join(cells) + "</tr>")
    table = _table(
        "Ablation: mean ± standard deviation over the items of each variant",
        _colgroups(len(lead), shown),
        _header(lead, shown),
        "".join(body),
        "ablation table",
    )
    note = (
        "<p class=note>★ best of the column (↑ higher is better, ↓ lower is better; marked "
        "when two or more variants have a value). — absent (hover for the reason); "
        "n = items with a value when fewer than the variant's succeeded items; "
        "std is the sample standard deviation.</p>"
    )
    return (
        "<section aria-labelledby=h-ablation><h2 id=h-ablation>Ablation</h2>"
        f"{table}{note}</section>"
    )


def _swatch(i: int, line: bool = False) -> str:
    color = PALETTE[i % len(PALETTE)]
    if line:
        dash = DASHES[(i // len(PALETTE) + i) % len(DASHES)]
        return (
            f'<svg width="28" height="12" aria-hidden="true"><line x1="1" y1="6" x2="27" y2="6" '
            f'stroke="{color}" stroke-width="2.5" stroke-dasharray="{dash}"/></svg>'
        )
    return (
        f'<svg width="14" height="14" aria-hidden="true"><rect width="14" height="14" rx="2" '
        f'fill="{color}"/></svg>'
    )


def _legend(labels: Sequence[str], line: bool = False) -> str:
    items = "".join(f"<li>{_swatch(i, line)}{_e(lab)}</li>" for i, lab in enumerate(labels))
    return f'<ul class=legend aria-label="variants">{items}</ul>'


def _nice_step(span: float, n: int = 4) -> float:
    """A round step (1, 2, 2.5 or 5 times a power of ten) giving about ``n`` intervals."""
    raw = span / n if span > 0 else 1.0
    exp = 10 ** math.floor(math.log10(raw))
    return next(k * exp for k in (1, 2, 2.5, 5, 10) if k * exp >= raw * 0.999)


def _nice_range(lo: float, hi: float, n: int = 4) -> tuple[float, float, float]:
    """``(lo, hi, step)`` widened to whole steps."""
    step = _nice_step(hi - lo, n)
    return math.floor(lo / step + 1e-9) * step, math.ceil(hi / step - 1e-9) * step, step


def _tick_text(v: float, step: float) -> str:
    if abs(v) < step * 1e-6:
        return "0"
    decimals = max(0, -math.floor(math.log10(step) + 1e-9))
    if step * 10**decimals % 1 > 1e-6:  # 2.5, 0.25: one more place
        decimals += 1
    return f"{v:.{decimals}f}"


def _bar_chart(m: Metric, rows: Sequence[Mapping[str, Any]], chart_id: str) -> str:
    """One bar per variant with a value (mean; whisker ± std); zero baseline."""
    cells = [(i, r["label"], r["metrics"][m.key]) for i, r in enumerate(rows)]
    cells = [(i, lab, c) for i, lab, c in cells if c["mean"] is not None]
    top = max((c["mean"] + (c["std"] or 0.0)) for _, _, c in cells)
    bottom = min(0.0, min((c["mean"] - (c["std"] or 0.0)) for _, _, c in cells))
    lo, hi, step = _nice_range(bottom, max(top, 0.0), 3)
    if hi <= lo:
        hi = lo + 1.0
        step = 0.5
    n = len(cells)
    left, right, up, down = 44, 8, 22, 10
    bw, gap = 34, 16
    width = left + right + n * bw + (n + 1) * gap
    height = 150
    plot_h = height - up - down

    def y(v: float) -> float:
        return up + (hi - v) / ((hi - lo) or 1.0) * plot_h

    out = [
        f'<svg viewBox="0 0 {width} {height}" role="img" aria-labelledby="{chart_id}-t">',
        f'<title id="{chart_id}-t">{_e(m.label)}: '
        + "; ".join(f"{_e(lab)} {_fmt(c['mean'], m.digits)}" for _, lab, c in cells)
        + "</title>",
    ]
    for k in range(round((hi - lo) / step) + 1):
        v = lo + k * step
        yy = y(v)
        out.append(
            f'<line class="grid" x1="{left}" y1="{yy:.1f}" x2="{width - right}" y2="{yy:.1f}"/>'
            f'<text x="{left - 4}" y="{yy + 3.5:.1f}" font-size="10" text-anchor="end">'
            f"{_e(_tick_text(v, step))}</text>"
        )
    for k, (i, lab, c) in enumerate(cells):
        x = left + gap + k * (bw + gap)
        y0, y1 = y(0.0), y(c["mean"])
        top_y, h = min(y0, y1), abs(y1 - y0)
        color = PALETTE[i % len(PALETTE)]
        stroke = ' stroke="#1d232a" stroke-width="2"' if c["best"] else ""
        tip = f"{lab}: {_fmt(c['mean'], m.digits)}" + (
            f" ± {_fmt(c['std'], m.digits)}" if c["std"] is not None else ""
        )
        out.append(
            f'<rect class="bar" data-metric="{m.key}" data-variant="{_e(lab)}" x="{x}" '
            f'y="{top_y:.1f}" width="{bw}" height="{max(h, 0.5):.1f}" fill="{color}"{stroke}>'
            f"<title>{_e(tip)} (n={c['n']})</title></rect>"
        )
        if c["std"] is not None:
            ya, yb = y(c["mean"] - c["std"]), y(c["mean"] + c["std"])
            cx = x + bw / 2
            out.append(
                f'<path class="whisker" d="M{cx:.1f} {ya:.1f}V{yb:.1f}M{cx - 5:.1f} {ya:.1f}'
                f'h10M{cx - 5:.1f} {yb:.1f}h10"/>'
            )
        label = _fmt(c["mean"], m.digits) + (" ★" if c["best"] else "")
        ly = min(top_y, y(c["mean"] + (c["std"] or 0.0))) - 4
        out.append(
            f'<text x="{x + bw / 2:.1f}" y="{max(ly, 10):.1f}" font-size="10" '
            f'text-anchor="middle">{_e(label)}</text>'
        )
    out.append(
        f'<line class="axis" x1="{left}" y1="{y(0.0):.1f}" x2="{width - right}" '
        f'y2="{y(0.0):.1f}"/></svg>'
    )
    return "".join(out)


def _bars(report: Mapping[str, Any], shown: list[Metric]) -> str:
    rows = report["ablation"]
    figs = []
    for m in shown:
        if not any(r["metrics"][m.key]["mean"] is not None for r in rows):
            continue
        unit = f" ({m.unit})" if m.unit else ""
        figs.append(
            f'<figure class="chart" data-metric="{m.key}"><figcaption>{_e(m.label)}{_e(unit)}, '
            f"{m.direction} is better</figcaption>{_bar_chart(m, rows, f'bar-{m.key}')}</figure>"
        )
    if not figs:
        return ""
    return (
        "<section aria-labelledby=h-bars><h2 id=h-bars>Metrics by variant</h2>"
        + _legend([r["label"] for r in rows])
        + "<p class=note>Bars: the mean over the variant's items; whiskers: ± one standard "
        "deviation; outlined ★: the best.</p>"
        + f"<div class=charts>{''.join(figs)}</div></section>"
    )


def _curve_chart(key: str, curves: Sequence[Mapping[str, Any]], labels: list[str]) -> str:
    m = BY_KEY.get(key)
    name = m.label if m else key
    pts = [x for c in curves for x in c["mean"] if x is not None]
    if not pts:
        return ""
    frames = max(len(c["mean"]) for c in curves)
    lo, hi = min(pts), max(pts)
    if hi - lo < 1e-12:
        lo, hi = lo - 0.5 * (abs(lo) or 1.0) * 0.01, hi + 0.5 * (abs(hi) or 1.0) * 0.01
    lo, hi, step = _nice_range(lo, hi, 4)
    width, height = 560, 220
    left, right, up, down = 52, 12, 10, 30
    pw, ph = width - left - right, height - up - down

    def x(f: int) -> float:
        return left + (f / max(frames - 1, 1)) * pw

    def y(v: float) -> float:
        return up + (hi - v) / (hi - lo) * ph

    cid = f"curve-{key}"
    out = [
        f'<svg viewBox="0 0 {width} {height}" role="img" aria-labelledby="{cid}-t">',
        f'<title id="{cid}-t">{_e(name)} per frame, {len(curves)} variant'
        f"{'s' if len(curves) != 1 else ''}, {frames} frames</title>",
    ]
    for k in range(round((hi - lo) / step) + 1):
        v = lo + k * step
        yy = y(v)
        out.append(
            f'<line class="grid" x1="{left}" y1="{yy:.1f}" x2="{width - right}" y2="{yy:.1f}"/>'
            f'<text x="{left - 5}" y="{yy + 3.5:.1f}" font-size="10" text-anchor="end">'
            f"{_e(_tick_text(v, step))}</text>"
        )
    ticks = sorted({0, (frames - 1) // 2, frames - 1})
    for f in ticks:
        out.append(
            f'<text x="{x(f):.1f}" y="{height - down + 14}" font-size="10" '
            f'text-anchor="middle">{f}</text>'
        )
    out.append(
        f'<text x="{left + pw / 2:.1f}" y="{height - 3}" font-size="10" '
        'text-anchor="middle">frame</text>'
        f'<line class="axis" x1="{left}" y1="{up + ph}" x2="{width - right}" y2="{up + ph}"/>'
        f'<line class="axis" x1="{left}" y1="{up}" x2="{left}" y2="{up + ph}"/>'
    )
    for c in curves:
        i = labels.index(c["variant"]) if c["variant"] in labels else 0
        color = PALETTE[i % len(PALETTE)]
        dash = DASHES[(i // len(PALETTE) + i) % len(DASHES)]
        # a gap (None) splits the line; a lone point is drawn as a dot
        runs: list[list[tuple[float, float]]] = [[]]
        for f, v in enumerate(c["mean"]):
            if v is None:
                runs.append([])
            else:
                runs[-1].append((x(f), y(v)))
        for run in (r for r in runs if r):
            if len(run) == 1:
                out.append(
                    f'<circle class="curve-dot" cx="{run[0][0]:.1f}" cy="{run[0][1]:.1f}" r="2.5" '
                    f'fill="{color}"/>'
                )
                continue
            d = " ".join(f"{px:.1f},{py:.1f}" for px, py in run)
            out.append(
                f'<polyline class="curve" data-metric="{_e(key)}" data-variant="{_e(c["variant"])}"'
                f' points="{d}" fill="none" stroke="{color}" stroke-width="2" '
                f'stroke-dasharray="{dash}" stroke-linejoin="round"/>'
            )
    out.append("</svg>")
    return "".join(out)


def _curves(report: Mapping[str, Any]) -> str:
    labels = list(report["variants"])
    figs = []
    for key, curves in report["per_frame"].items():
        svg = _curve_chart(key, curves, labels)
        if not svg:
            continue
        m = BY_KEY.get(key)
        cap = (
            (m.label + (f" ({m.unit})" if m.unit else "") + f", {m.direction} is better")
            if m
            else key
        )
        figs.append(
            f'<figure class="curve-chart" data-metric="{_e(key)}"><figcaption>{_e(cap)}, per '
            f"frame (mean over the variant's items)</figcaption>{svg}</figure>"
        )
    if not figs:
        return ""
    return (
        "<section aria-labelledby=h-curves><h2 id=h-curves>Per-frame curves</h2>"
        + _legend(labels, line=True)
        + f"<div class=curves>{''.join(figs)}</div></section>"
    )


def _items_table(report: Mapping[str, Any], shown: list[Metric]) -> str:
    keys = _vary_keys(report)
    lead = ["Item", *keys, "State"]
    body = []
    for r in report["items"]:
        cells = [
            f"<th scope=row>{_e(r['item'])}</th>",
            *(
                f"<td class=text>{_e(_value_text(r['variant'][k]) if k in r['variant'] else '')}"
                "</td>"
                for k in keys
            ),
            f'<td class="text state-{_e(r["state"])}">{_e(r["state"])}</td>',
        ]
        for m in shown:
            v = r["metrics"][m.key]
            if v is None:
                cells.append(_absent_cell(r["absent"].get(m.key, "")))
            else:
                cells.append(f"<td>{_fmt(v, m.digits)}</td>")
        body.append("<tr class=item>" + "".join(cells) + "</tr>")
    table = _table(
        "Every item", _colgroups(len(lead), shown), _header(lead, shown), "".join(body), "items"
    )
    return f"<section aria-labelledby=h-items><h2 id=h-items>Items</h2>{table}</section>"


def _failed(report: Mapping[str, Any]) -> str:
    if not report["failed"]:
        return ""
    lis = "".join(
        f"<li><strong>{_e(f['item'])}</strong> ({_e(f['variant_label'])}): "
        f'<span class="state-{_e(f["state"])}">{_e(f["state"])}</span>'
        + (f" — {_e(f['error'])}" if f.get("error") else "")
        + (f" <code>{_e(f['job_id'])}</code>" if f.get("job_id") else "")
        + "</li>"
        for f in report["failed"]
    )
    return (
        "<section aria-labelledby=h-failed><h2 id=h-failed>Items that did not succeed</h2>"
        f"<ul class=failed>{lis}</ul><p class=note>They count in no mean.</p></section>"
    )


def _absent(report: Mapping[str, Any]) -> str:
    if not report["absent"]:
        return ""
    lis = "".join(
        f"<li><strong>{_e(BY_KEY[k].label)}</strong>: {_e(reason)}</li>"
        for k, reason in report["absent"].items()
    )
    return (
        "<section aria-labelledby=h-absent><h2 id=h-absent>Not measured</h2>"
        f"<ul>{lis}</ul></section>"
    )


def _data_uri(data: bytes) -> str | None:
    if len(data) > MAX_THUMB_BYTES:
        return None
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        mime = "image/png"
    elif data.startswith(b"\xff\xd8\xff"):
        mime = "image/jpeg"
    elif data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        mime = "image/webp"
    else:
        return None  # not an image we know: never embedded under a guessed type
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _thumbnails(report: Mapping[str, Any], thumbs_root: Thumbs | None) -> str:
    if thumbs_root is None:
        return ""
    cards = []
    for r in report["items"]:
        if not r["thumbnails"] or not r["job_id"]:
            continue
        imgs = []
        for view, rel in r["thumbnails"].items():
            try:
                data = thumbs_root(str(r["job_id"]), str(rel))
            except OSError:
                data = None
            uri = _data_uri(data) if data else None
            if uri:
                alt = f"{r['item']}, {r['variant_label']}: {view}"
                imgs.append(f'<img src="{uri}" alt="{_e(alt)}" title="{_e(view)}">')
        if imgs:
            cards.append(
                f"<figure class=thumb-card><figcaption>{_e(r['item'])} · "
                f"{_e(r['variant_label'])}</figcaption><div>{''.join(imgs)}</div></figure>"
            )
    if not cards:
        return ""
    return (
        "<section aria-labelledby=h-thumbs><h2 id=h-thumbs>Thumbnails</h2>"
        "<p class=note>The reference view first, then the test views.</p>"
        f"<div class=thumbs>{''.join(cards)}</div></section>"
    )
