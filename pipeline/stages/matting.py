"""Local matting models (image -> alpha), their sidecar layout files, and a registry by name.

A model is a local file only, never downloaded: an exported program ``.pt2``
(``torch.export.save``), TorchScript ``.pt``/``.pth``/``.ts``, or ONNX ``.onnx`` (needs
onnxruntime). An optional sidecar JSON next to it, ``<model file>.json`` (``rvm.onnx.json``),
describes the layout the model expects (:class:`MattingSpec`); without one the defaults apply:
RGB in [0, 1], ``[N, 3, H, W]``, the long side capped at 1024 px, one alpha channel out.
The sidecar's spec and parsing (:class:`MattingSpec`, :func:`sidecar_path`,
:func:`load_spec`) live in :mod:`pipeline.stages.matting_spec` and are re-exported here.

:meth:`MattingModel.predict` runs ``batch`` frames of the same size per model call; a model
whose ONNX / ``torch.export`` input has a static batch dimension gets exactly that many
(padded), and static spatial dimensions fix the input size. Every failure is
:class:`~pipeline.stages.errors.MattingUnavailable` whose message names the model by its file
name only (job errors never show server paths).

The service picks models by name: :func:`parse_registry` reads ``name=path[,name=path...]``
and :func:`resolve_model` maps a requested name to its file.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.stages.errors import MattingUnavailable
from pipeline.stages.matting_spec import MattingSpec, _scrub, load_spec
from pipeline.stages.matting_spec import sidecar_path as sidecar_path  # re-export
from pipeline.stages.pixels import as_float_rgb, check_rgb

log = logging.getLogger(__name__)

_NAME_RE = re.compile(r"^[A-Za-z0-9._-]{1,64}$")


# --------------------------------------------------------------------------- model


_ORT_DTYPES: dict[str, Any] = {
    "tensor(float)": np.float32,
    "tensor(float16)": np.float16,
    "tensor(double)": np.float64,
    "tensor(uint8)": np.uint8,
}


class MattingModel:
    """A local matting model: torch.export (.pt2), TorchScript (.pt/.pth/.ts) or ONNX.

    ``spec`` defaults to the sidecar (:func:`load_spec`); ``max_side`` overrides its
    ``max_side``.
    """

    def __init__(
        self,
        path: str | Path,
        max_side: int | None = None,
        *,
        spec: MattingSpec | None = None,
    ) -> None:
        self.path = Path(path).expanduser()
        self.name = self.path.name
        if not self.path.is_file():
            raise MattingUnavailable(
                f"matting model {self.name!r} is not a file (models are never downloaded; "
                "give a local TorchScript, torch.export or ONNX file)"
            )
        spec = load_spec(self.path) if spec is None else spec
        if max_side is not None:
            spec = dataclasses.replace(spec, max_side=int(max_side))
        self.spec = spec
        # static input dims read from the model: batch, and (H, W) when both are fixed
        static_batch: int | None = None
        static_hw: tuple[int, int] | None = None
        suffix = self.path.suffix.lower()
        if suffix == ".onnx":
            static_batch, static_hw = self._load_onnx()
            self._kind = "onnx"
        elif suffix == ".pt2":
            static_batch, static_hw = self._load_export()
            self._kind = "torch"
        else:
            self._load_torchscript()
            self._kind = "torch"
        if static_hw is not None:
            if spec.input_size is not None and spec.input_size != static_hw:
                raise MattingUnavailable(
                    f"matting model {self.name}: sidecar input_size {list(spec.input_size)} "
                    f"but the model's input is fixed at {list(static_hw)}"
                )
            self.spec = spec = dataclasses.replace(spec, input_size=static_hw)
        self._fixed_batch = static_batch
        self._batch = static_batch if static_batch is not None else spec.batch

    @property
    def max_side(self) -> int:
        return self.spec.max_side

    @property
    def batch(self) -> int:
        """Frames per model call."""
        return self._batch

    # ---------------------------------------------------------------- loading

    def _fail(self, what: str, exc: BaseException) -> MattingUnavailable:
        return MattingUnavailable(f"{what}: {_scrub(str(exc), self.path)}")

    def _load_onnx(self) -> tuple[int | None, tuple[int, int] | None]:
        try:
            import onnxruntime as ort
        except ImportError as exc:
            raise MattingUnavailable(
                f"{self.name} is an ONNX model but onnxruntime is not installed"
            ) from exc
        avail = ort.get_available_providers()
        providers = [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in avail]
        try:
            self._session = ort.InferenceSession(str(self.path), providers=providers or avail)
        except Exception as exc:  # noqa: BLE001 - any loader failure is the same error
            raise self._fail(f"cannot load ONNX model {self.name}", exc) from exc
        inputs = self._session.get_inputs()
        if len(inputs) != 1:
            names = ", ".join(i.name for i in inputs)
            raise MattingUnavailable(
                f"matting model {self.name} has {len(inputs)} inputs ({names}); only models "
                "with one image input are supported"
            )
        inp = inputs[0]
        self._input_name = inp.name
        if inp.type not in _ORT_DTYPES:
            raise MattingUnavailable(
                f"matting model {self.name}: unsupported input type {inp.type}"
            )
        self._input_dtype = _ORT_DTYPES[inp.type]
        return self._static_dims(list(inp.shape))

    def _load_export(self) -> tuple[int | None, tuple[int, int] | None]:
        import torch

        try:
            program = torch.export.load(str(self.path))
            self._module = program.module()
        except Exception as exc:  # noqa: BLE001
            raise self._fail(f"cannot load {self.name} as a torch.export program", exc) from exc
        self._input_dtype = np.float32
        users = list(program.graph_signature.user_inputs)
        if len(users) != 1:
            raise MattingUnavailable(
                f"matting model {self.name} has {len(users)} inputs; only models with one "
                "image input are supported"
            )
        for node in program.graph.nodes:
            if node.op == "placeholder" and node.name == users[0]:
                val = node.meta.get("val")
                if val is not None and hasattr(val, "shape"):
                    return self._static_dims(list(val.shape))
        return None, None

    def _load_torchscript(self) -> None:
        import warnings

        import torch

        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                self._module = torch.jit.load(str(self.path), map_location="cpu").eval()
        except Exception as exc:  # noqa: BLE001
            raise self._fail(f"cannot load {self.name} as a TorchScript model", exc) from exc
        self._input_dtype = np.float32

    def _static_dims(self, shape: list[Any]) -> tuple[int | None, tuple[int, int] | None]:
        """(static batch, static (H, W)) from a model's declared input shape; checks that a
        fixed channel dimension is 3 where ``layout`` puts it."""
        if len(shape) != 4:
            raise MattingUnavailable(
                f"matting model {self.name}: input must be 4-D [N, C, H, W] or [N, H, W, C], "
                f"the model declares {len(shape)}-D"
            )

        def fixed(d: Any) -> int | None:
            return int(d) if isinstance(d, int) and not isinstance(d, bool) and d > 0 else None

        dims = [fixed(d) for d in shape]
        c_ax, h_ax, w_ax = (1, 2, 3) if self.spec.layout == "nchw" else (3, 1, 2)
        if dims[c_ax] is not None and dims[c_ax] != 3:
            other = "nhwc" if self.spec.layout == "nchw" else "nchw"
            hint = ""
            if dims[4 - c_ax] == 3:
                hint = f' (it looks {other}: set "layout": "{other}" in {self.name}.json)'
            raise MattingUnavailable(
                f"matting model {self.name}: input has {dims[c_ax]} channels where layout "
                f"{self.spec.layout!r} expects 3{hint}"
            )
        h, w = dims[h_ax], dims[w_ax]
        return dims[0], ((h, w) if h is not None and w is not None else None)

    # ---------------------------------------------------------------- inference

    def __call__(self, img: np.ndarray) -> np.ndarray:
        """Alpha float32 [H, W] in [0, 1] for one RGB(A) frame."""
        return self.predict([img])[0]

    def predict(self, frames: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Alpha float32 [H, W] in [0, 1] per RGB(A) frame (uint8, or float in [0, 1]), each
        at its frame's own size; frames that map to the same model input size are stacked,
        ``batch`` per model call."""
        for i, f in enumerate(frames):
            check_rgb(f"frames[{i}]", f)
        groups: dict[tuple[int, int], list[int]] = {}
        for i, f in enumerate(frames):
            groups.setdefault(self.spec.target_size(*f.shape[:2]), []).append(i)
        out: list[np.ndarray | None] = [None] * len(frames)
        for size, idx in groups.items():
            start = 0
            while start < len(idx):
                chunk = idx[start : start + self._batch]
                try:
                    alphas = self._run_chunk([frames[i] for i in chunk], size)
                except MattingUnavailable:
                    if len(chunk) == 1 or self._fixed_batch is not None:
                        raise
                    # a model traced with batch 1 (TorchScript cannot tell us): go one by one
                    log.warning(
                        "matting model %s failed on a batch of %d; running one frame per call",
                        self.name,
                        len(chunk),
                    )
                    self._batch = 1
                    continue
                for i, a in zip(chunk, alphas, strict=True):
                    out[i] = a
                start += len(chunk)
        return [a for a in out if a is not None]

    def _prepare(self, frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        import cv2

        sp = self.spec
        rgb = as_float_rgb(frame)
        h, w = rgb.shape[:2]
        th, tw = size
        if (th, tw) != (h, w):
            interp = cv2.INTER_AREA if th * tw < h * w else cv2.INTER_LINEAR
            rgb = cv2.resize(rgb, (tw, th), interpolation=interp)
        if sp.channels == "bgr":
            rgb = rgb[..., ::-1]
        if sp.input_range == "0-255":
            rgb = rgb * np.float32(255.0)
        if sp.mean != (0.0, 0.0, 0.0) or sp.std != (1.0, 1.0, 1.0):
            rgb = (rgb - np.asarray(sp.mean, np.float32)) / np.asarray(sp.std, np.float32)
        return rgb.astype(np.float32, copy=False)

    def _run_chunk(self, chunk: Sequence[np.ndarray], size: tuple[int, int]) -> list[np.ndarray]:
        import cv2

        sp = self.spec
        x = np.stack([self._prepare(f, size) for f in chunk])  # [n, H, W, 3]
        n = len(chunk)
        if self._fixed_batch is not None and self._fixed_batch > n:
            x = np.concatenate([x, np.repeat(x[-1:], self._fixed_batch - n, axis=0)])
        if sp.layout == "nchw":
            x = x.transpose(0, 3, 1, 2)
        if self._input_dtype == np.uint8:
            x = np.clip(np.rint(x), 0, 255)
        x = np.ascontiguousarray(x, dtype=self._input_dtype)
        outputs = self._forward(x)
        if sp.output_index >= len(outputs):
            raise MattingUnavailable(
                f"matting model {self.name} has {len(outputs)} output(s); sidecar "
                f"output_index is {sp.output_index}"
            )
        y = self._alpha_maps(np.asarray(outputs[sp.output_index]), len(x), size)[:n]
        if sp.output == "logits":
            from scipy.special import expit

            y = expit(y)
        if np.isnan(y).any():
            raise MattingUnavailable(f"matting model {self.name} returned NaN")
        res = []
        for f, a in zip(chunk, y, strict=True):
            h, w = f.shape[:2]
            a = np.ascontiguousarray(a, dtype=np.float32)
            if a.shape != (h, w):
                a = cv2.resize(a, (w, h), interpolation=cv2.INTER_LINEAR)
            res.append(np.clip(a, 0.0, 1.0).astype(np.float32, copy=False))
        return res

    def _forward(self, x: np.ndarray) -> list[Any]:
        try:
            if self._kind == "onnx":
                return list(self._session.run(None, {self._input_name: x}))
            import torch

            with torch.no_grad():
                y = self._module(torch.from_numpy(x))
            if isinstance(y, Mapping):
                y = list(y.values())
            if not isinstance(y, tuple | list):
                y = [y]
            return [t.detach().cpu().float().numpy() if hasattr(t, "detach") else t for t in y]
        except Exception as exc:  # noqa: BLE001
            raise self._fail(f"matting model {self.name} failed", exc) from exc

    def _alpha_maps(self, y: np.ndarray, n: int, size: tuple[int, int]) -> np.ndarray:
        """[n, h, w] from a model output [n, C, h, w] / [n, h, w, C] / [n, h, w] / [h, w]."""
        shape = y.shape
        bad = MattingUnavailable(
            f"matting model {self.name} must return alpha as [N, 1, H, W], [N, H, W, 1] or "
            f"[N, H, W] for N = {n}, got shape {tuple(shape)}"
        )
        if y.ndim == 2 and n == 1:
            maps = y[None]
        elif y.ndim == 3 and shape[0] == n:
            maps = y
        elif y.ndim == 4 and shape[0] == n:
            # channel axis follows ``layout`` unless only the other reading matches the input
            c_ax = 1 if self.spec.layout == "nchw" else 3
            other = 4 - c_ax
            spatial = tuple(d for a, d in enumerate(shape[1:], 1) if a != c_ax)
            spatial_other = tuple(d for a, d in enumerate(shape[1:], 1) if a != other)
            if spatial != size and spatial_other == size:
                c_ax = other
            ch = self.spec.output_channel
            if ch >= shape[c_ax]:
                raise MattingUnavailable(
                    f"matting model {self.name} returns {shape[c_ax]} channel(s) (shape "
                    f"{tuple(shape)}); sidecar output_channel is {ch}"
                )
            maps = np.take(y, ch, axis=c_ax)
        else:
            raise bad
        # a map at another resolution is fine (resized back), but not at another aspect ratio
        # (a flattened or transposed output)
        oh, ow = maps.shape[1:]
        if min(oh, ow) < 1 or abs(math.log((oh / size[0]) / (ow / size[1]))) > math.log(2.0):
            raise bad
        return maps


# --------------------------------------------------------------------------- registry


def parse_registry(text: str) -> dict[str, Path]:
    """``name=path[,name=path...]`` -> {name: path}. Names match ``[A-Za-z0-9._-]{1,64}``;
    whitespace around items is ignored, as are empty items; paths cannot contain commas.
    A bad or duplicate name, or an item without ``=path``, is ValueError."""
    out: dict[str, Path] = {}
    for pos, raw in enumerate((text or "").split(","), 1):
        item = raw.strip()
        if not item:
            continue
        name, sep, path = item.partition("=")
        name, path = name.strip(), path.strip()
        if not sep or not path:
            raise ValueError(f"matting registry item {pos} ({name or item!r}) must be name=path")
        if not _NAME_RE.match(name):
            raise ValueError(
                f"matting registry item {pos}: bad model name {name!r} (1-64 of A-Z a-z 0-9 . _ -)"
            )
        if name in out:
            raise ValueError(f"matting registry: duplicate model name {name!r}")
        out[name] = Path(path).expanduser()
    return out


def available(registry: Mapping[str, Path]) -> list[str]:
    """The registered model names, sorted."""
    return sorted(registry)


def resolve_model(name: str, registry: Mapping[str, Path]) -> Path:
    """The file of the model registered as ``name``; MattingUnavailable for an unknown name
    (the message lists the registered names, never their paths)."""
    if isinstance(name, str) and name in registry:
        return Path(registry[name])
    shown = name if isinstance(name, str) else str(name)
    if len(shown) > 64:
        shown = shown[:61] + "..."
    names = ", ".join(available(registry)) or "none"
    raise MattingUnavailable(f"unknown matting model {shown!r}; registered: {names}")
