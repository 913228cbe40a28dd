"""The pipeline's settings as the service sees them: read from ``pipeline_settings.json``.

That file is the JSON schema of every pipeline setting, keyed ``section.field`` (written by
``make schema`` from ``pipeline.config.settings_schema()``; a test fails while it is
stale). ``JobOptions`` takes each mapped field's bounds, description and the key it sets
from here, so the service repeats none of the pipeline's limits and still imports neither
the pipeline nor torch.
"""

from __future__ import annotations

import json
import math
from functools import cache
from importlib import resources
from typing import Any

from pydantic import Field

SETTINGS_FILE = "pipeline_settings.json"


@cache
def pipeline_settings() -> dict[str, dict[str, Any]]:
    """Setting key -> its JSON schema (type, bounds, default, description)."""
    text = resources.files("api_schema").joinpath(SETTINGS_FILE).read_text(encoding="utf-8")
    data: dict[str, dict[str, Any]] = json.loads(text)
    return data


def _value_schema(schema: dict[str, Any]) -> dict[str, Any]:
    """The non-null branch of an optional setting (``X | None``), else the schema itself."""
    branches = [b for b in schema.get("anyOf", []) if b.get("type") != "null"]
    return branches[0] if len(branches) == 1 else schema


def setting_bounds(key: str) -> tuple[float, float]:
    """The inclusive numeric bounds of a setting (-inf/inf where it has none)."""
    s = _value_schema(pipeline_settings()[key])
    lo = max(s.get("minimum", -math.inf), s.get("exclusiveMinimum", -math.inf))
    hi = min(s.get("maximum", math.inf), s.get("exclusiveMaximum", math.inf))
    return lo, hi


def config_option(
    key: str,
    *,
    ge: int | None = None,
    le: int | None = None,
    description: str | None = None,
    max_length: int | None = None,
) -> Any:
    """A ``JobOptions`` field that sets pipeline setting ``key``: optional (None keeps the
    preset's value), with the setting's bounds — narrowed by ``ge``/``le`` where the service
    allows less — and its description unless one is given."""
    if key not in pipeline_settings():
        raise KeyError(f"{key!r} is not a pipeline setting ({SETTINGS_FILE})")
    s = _value_schema(pipeline_settings()[key])
    bounds: dict[str, Any] = {}
    if "minimum" in s or ge is not None:
        bounds["ge"] = max(v for v in (s.get("minimum"), ge) if v is not None)
    if "maximum" in s or le is not None:
        bounds["le"] = min(v for v in (s.get("maximum"), le) if v is not None)
    if "exclusiveMinimum" in s:
        bounds["gt"] = s["exclusiveMinimum"]
    if "exclusiveMaximum" in s:
        bounds["lt"] = s["exclusiveMaximum"]
    return Field(
        default=None,
        description=description or pipeline_settings()[key].get("description"),
        json_schema_extra={"config_key": key},
        max_length=max_length,
        **bounds,
    )
