"""The sidecar layout file of a local matting model: :class:`MattingSpec` and its parsing.

``<model file>.json`` next to a model (``rvm.onnx.json``, :func:`sidecar_path`) describes
the layout the model expects; :func:`load_spec` reads and validates it (unknown keys and bad
values are :class:`~pipeline.stages.errors.MattingUnavailable` naming the key) and gives the
defaults without one. ``_scrub`` strips the server's directories from an exception's text
(the model loader uses it too). The model and the registry are in
:mod:`pipeline.stages.matting`, which re-exports these names.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pipeline.stages.errors import MattingUnavailable

_MAX_EXC_CHARS = 400


@dataclass(frozen=True)
class MattingSpec:
    """How to feed a matting model and read its alpha (the sidecar ``<model>.json``).

    ``input_size``: ``None`` keeps the aspect ratio with the long side capped at
    ``max_side`` (never upscaled), else the exact ``(H, W)`` fed to the model.
    ``size_multiple``: with ``input_size`` ``None``, round each side to a multiple of it
    (nets that need sides divisible by 32). Pixels are scaled to ``input_range``, then
    ``(x - mean) / std`` per channel (in ``channels`` order). ``output`` ``logits`` is passed
    through a sigmoid. ``output_index`` picks one output of a multi-output model,
    ``output_channel`` one channel of a multi-channel output. ``batch``: most frames per call.
    """

    input_size: tuple[int, int] | None = None
    max_side: int = 1024
    size_multiple: int = 1
    channels: Literal["rgb", "bgr"] = "rgb"
    input_range: Literal["0-1", "0-255"] = "0-1"
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    layout: Literal["nchw", "nhwc"] = "nchw"
    output: Literal["alpha", "logits"] = "alpha"
    output_index: int = 0
    output_channel: int = 0
    batch: int = 4

    @classmethod
    def from_dict(cls, data: Any, source: str = "sidecar") -> MattingSpec:
        """Validate a parsed sidecar; any unknown key or bad value is MattingUnavailable
        naming ``source`` and the key."""
        if not isinstance(data, Mapping):
            raise MattingUnavailable(f"{source}: must be a JSON object, got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(str(k) for k in data if k not in known)
        if unknown:
            raise MattingUnavailable(
                f"{source}: unknown key(s) {', '.join(map(repr, unknown))}; "
                f"allowed: {', '.join(sorted(known))}"
            )
        kw: dict[str, Any] = {}
        for key, value in data.items():
            kw[key] = _PARSERS[key](source, key, value)
        return cls(**kw)

    def target_size(self, h: int, w: int) -> tuple[int, int]:
        """(H, W) fed to the model for a frame of ``h`` x ``w`` pixels."""
        if self.input_size is not None:
            return self.input_size
        s = min(1.0, self.max_side / max(h, w))
        m = self.size_multiple
        return (max(m, round(h * s / m) * m), max(m, round(w * s / m) * m))


def _bad(source: str, key: str, value: Any, want: str) -> MattingUnavailable:
    shown = repr(value)
    if len(shown) > 80:
        shown = shown[:77] + "..."
    return MattingUnavailable(f"{source}: key {key!r} must be {want}, got {shown}")


def _int(source: str, key: str, value: Any, lo: int, hi: int | None = None) -> int:
    ok = isinstance(value, int) and not isinstance(value, bool)
    if not ok or value < lo or (hi is not None and value > hi):
        rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise _bad(source, key, value, f"an integer {rng}")
    return int(value)


def _choice(*options: str) -> Any:
    def parse(source: str, key: str, value: Any) -> str:
        if not isinstance(value, str) or value.lower() not in options:
            raise _bad(source, key, value, "one of " + ", ".join(map(repr, options)))
        return value.lower()

    return parse


def _floats3(positive: bool) -> Any:
    def parse(source: str, key: str, value: Any) -> tuple[float, float, float]:
        want = "a list of 3 " + ("positive numbers" if positive else "numbers")
        if not isinstance(value, list | tuple) or len(value) != 3:
            raise _bad(source, key, value, want)
        out = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise _bad(source, key, value, want)
            if positive and v <= 0:
                raise _bad(source, key, value, want)
            out.append(float(v))
        return (out[0], out[1], out[2])

    return parse


def _input_size(source: str, key: str, value: Any) -> tuple[int, int] | None:
    want = "null, an integer >= 1, or [H, W] integers >= 1"
    if value is None:
        return None
    if isinstance(value, int) and not isinstance(value, bool):
        s = _int(source, key, value, 1, 16384)
        return (s, s)
    if isinstance(value, list | tuple) and len(value) == 2:
        if all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 16384 for v in value):
            return (int(value[0]), int(value[1]))
    raise _bad(source, key, value, want)


_PARSERS: dict[str, Any] = {
    "input_size": _input_size,
    "max_side": lambda s, k, v: _int(s, k, v, 8, 16384),
    "size_multiple": lambda s, k, v: _int(s, k, v, 1, 1024),
    "channels": _choice("rgb", "bgr"),
    "input_range": _choice("0-1", "0-255"),
    "mean": _floats3(positive=False),
    "std": _floats3(positive=True),
    "layout": _choice("nchw", "nhwc"),
    "output": _choice("alpha", "logits"),
    "output_index": lambda s, k, v: _int(s, k, v, 0),
    "output_channel": lambda s, k, v: _int(s, k, v, 0),
    "batch": lambda s, k, v: _int(s, k, v, 1, 1024),
}


def sidecar_path(model_path: str | Path) -> Path:
    """``<model file>.json`` next to the model (``rvm.onnx`` -> ``rvm.onnx.json``)."""
    p = Path(model_path).expanduser()
    return p.with_name(p.name + ".json")


def load_spec(model_path: str | Path) -> MattingSpec:
    """The model's :class:`MattingSpec` from its sidecar, or the defaults without one."""
    side = sidecar_path(model_path)
    if not side.is_file():
        return MattingSpec()
    try:
        data = json.loads(side.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MattingUnavailable(
            f"cannot read matting sidecar {side.name}: {_scrub(str(exc), side)}"
        ) from exc
    return MattingSpec.from_dict(data, source=f"matting sidecar {side.name}")


def _scrub(msg: str, path: Path) -> str:
    """An exception's text without the server's directories, shortened."""
    files = {path, path.absolute()}
    try:
        files.add(path.resolve())
    except OSError:
        pass
    repl = {str(p): path.name for p in files}
    for p in files:
        if len(str(p.parent)) > 1:
            repl.setdefault(str(p.parent), "<dir>")
    for text in sorted(repl, key=len, reverse=True):
        msg = msg.replace(text, repl[text])
    msg = " ".join(msg.split())
    return msg if len(msg) <= _MAX_EXC_CHARS else msg[: _MAX_EXC_CHARS - 3] + "..."
