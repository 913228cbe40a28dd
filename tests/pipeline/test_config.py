"""The config tree: every setting is read by the code it configures; presets and overrides."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import pipeline
from pipeline.config import _PAPER, STAGES, PipelineConfig, preset

ROOT = Path(pipeline.__file__).parent


def _leaf_keys() -> list[tuple[str, str]]:
    out = []
    for section, info in PipelineConfig.model_fields.items():
        fields = getattr(info.annotation, "model_fields", None)
        out += [(section, f) for f in fields] if fields else [("", section)]
    return out


def test_every_setting_is_read_outside_the_config() -> None:
    """No dead settings: each field name is read (``.name`` or a by-name lookup such as the
    deform layer's dataclass fields) somewhere in the pipeline or worker code."""
    sources = [
        p.read_text()
        for base in (ROOT, ROOT.parent / "worker")
        for p in base.rglob("*.py")
        if p.name not in ("config.py", "config_preprocess.py")
    ]
    code = "\n".join(sources)
    unread = [
        f"{s}.{f}" if s else f
        for s, f in _leaf_keys()
        if f != "preset" and not re.search(rf"\.{f}\b|\b{f}: |['\"]{f}['\"]", code)
    ]
    assert not unread, f"settings nothing reads: {unread}"


def test_stage_sections_and_paper_preset() -> None:
    assert set(STAGES) <= set(PipelineConfig.model_fields)
    paper = preset("paper")
    for key, value in _PAPER.items():
        node = paper
        for part in key.split("."):
            node = getattr(node, part)
        assert node == (tuple(value) if isinstance(value, list) else value), key
    with pytest.raises(ValueError, match="unknown config key"):
        preset().with_overrides(["dynamic.no_such_key=1"])
