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


class SettingError(ValueError):
    """A setting key or value a job may not use; the message says why and what to use."""


# set by the worker or the operator, never by a job: local files, the device, the renderer
def _refused(key: str) -> str | None:
    if key.endswith("_path"):
        return "a local file or folder is chosen by the operator, never by a job"
    if key == "device" or key.endswith(".device"):
        return "the device is the worker's choice"
    if key.endswith(".backend"):
        return "the renderer backend is the worker's choice"
    return None


def resolve_setting_key(name: str) -> str:
    """The pipeline setting ``name`` means: a dotted key as is, a bare field name
    (``skinning``) when exactly one section has it (``dynamic.skinning``). SettingError
    for an unknown name (with the closest keys) or an ambiguous one (with the candidates)."""
    import difflib

    keys = pipeline_settings()
    if name in keys:
        return name
    if "." not in name:
        found = sorted(k for k in keys if k.rsplit(".", 1)[-1] == name)
        if len(found) == 1:
            return found[0]
        if found:
            raise SettingError(
                f"setting {name!r} is ambiguous: it is {', '.join(found)}; give the dotted key"
            )
    close = difflib.get_close_matches(name, list(keys), n=3, cutoff=0.6)
    hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    raise SettingError(f"unknown pipeline setting {name!r}{hint}")


Scalar = bool | int | float | str | None


def check_setting(key: str, value: Scalar) -> Scalar:
    """``value`` checked against the settings schema of ``key`` (which must exist and be
    one a job may set): type (integers are JSON integers, never ``true`` or ``8.0``),
    enum, bounds. Returns the value; SettingError says what is wrong."""
    if key not in pipeline_settings():
        resolve_setting_key(key)  # raises with the closest keys
    why = _refused(key)
    if why is not None:
        raise SettingError(f"setting {key!r} cannot be set by a job: {why}")
    schema = pipeline_settings()[key]
    nullable = any(b.get("type") == "null" for b in schema.get("anyOf", []))
    s = _value_schema(schema)
    if value is None:
        if nullable:
            return None
        raise SettingError(f"setting {key!r} cannot be null")
    kind = s.get("type")
    ok = {
        "integer": isinstance(value, int) and not isinstance(value, bool),
        "number": isinstance(value, int | float) and not isinstance(value, bool),
        "boolean": isinstance(value, bool),
        "string": isinstance(value, str),
    }.get(str(kind))
    if ok is None:
        raise SettingError(f"setting {key!r} is a {kind or 'compound value'}: only scalars here")
    if not ok:
        raise SettingError(f"setting {key!r} must be a JSON {kind}, got {value!r}")
    if "enum" in s and value not in s["enum"]:
        raise SettingError(f"setting {key!r} must be one of {s['enum']}, got {value!r}")
    if kind in ("integer", "number"):
        num = float(value)
        if not math.isfinite(num):
            raise SettingError(f"setting {key!r} must be finite, got {value!r}")
        lo, hi = setting_bounds(key)
        lo_ex = "exclusiveMinimum" in s and s["exclusiveMinimum"] >= s.get("minimum", -math.inf)
        hi_ex = "exclusiveMaximum" in s and s["exclusiveMaximum"] <= s.get("maximum", math.inf)
        if num < lo or (lo_ex and num == lo) or num > hi or (hi_ex and num == hi):
            left = f"({lo}" if lo_ex else f"[{lo}"
            right = f"{hi})" if hi_ex else f"{hi}]"
            raise SettingError(f"setting {key!r} must lie in {left}, {right}, got {value!r}")
    return value
