"""What a local Zero123-family model folder must hold (checked before any library loads it).

Two diffusers layouts are accepted, both with ``model_index.json``, ``image_encoder/``
(``CLIPVisionModelWithProjection``), ``vae/`` (``AutoencoderKL``), ``unet/``
(``UNet2DConditionModel``, 8 input channels), ``scheduler/`` and ``feature_extractor/``:

- ``cc_projection/``: the community ``Zero1to3StableDiffusionPipeline`` conversion of
  Zero123-XL (a ``Linear(772, 768)`` stored as ``projection.weight`` / ``projection.bias``);
- ``clip_camera_projection/``: the ``Zero123Pipeline`` conversions of Zero123-XL and
  Stable-Zero123 (the same layer stored as ``proj.weight`` / ``proj.bias``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from pipeline.guidance.errors import GuidanceModelError

PROJECTIONS = ("cc_projection", "clip_camera_projection")
MODEL_WEIGHTS = ("diffusion_pytorch_model.safetensors", "diffusion_pytorch_model.bin")
CLIP_WEIGHTS = ("model.safetensors", "pytorch_model.bin")
_INDEX = ".index.json"  # sharded checkpoints name an index file instead
FP16 = "fp16"  # the variant some conversions ship alone: name.fp16.ext


def _variant(name: str) -> str:
    stem, ext = name.rsplit(".", 1)
    return f"{stem}.{FP16}.{ext}"


@dataclass(frozen=True)
class ModelLayout:
    """A checked folder: its root and the name of its camera-projection component."""

    root: Path
    projection: str

    def weights(self, component: str) -> Path:
        """The weights file of ``component`` (the first accepted name present, the fp16
        variant last)."""
        names = CLIP_WEIGHTS if component == "image_encoder" else MODEL_WEIGHTS
        for n in (*names, *map(_variant, names)):
            if (self.root / component / n).is_file():
                return self.root / component / n
        raise GuidanceModelError(f"{self.root / component}: no weights file ({' or '.join(names)})")

    def variant(self, component: str) -> str | None:
        """``"fp16"`` when ``component`` has only fp16-variant weights, else ``None``."""
        names = CLIP_WEIGHTS if component == "image_encoder" else MODEL_WEIGHTS
        return None if _has_weights(self.root / component, names) else FP16


def _read_json(root: Path, rel: str, problems: list[str]) -> dict | None:
    path = root / rel
    if not path.is_file():
        problems.append(f"missing {rel}")
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        problems.append(f"unreadable {rel} ({e})")
        return None
    if not isinstance(data, dict):
        problems.append(f"{rel} is not a JSON object")
        return None
    return data


def _has_weights(folder: Path, names: tuple[str, ...], variants: bool = False) -> bool:
    every = (*names, *map(_variant, names)) if variants else names
    return any((folder / n).is_file() or (folder / (n + _INDEX)).is_file() for n in every)


def inspect_model_folder(path: str | Path | None) -> ModelLayout:
    """Check ``path`` holds a Zero123-family diffusers folder; one
    :class:`GuidanceModelError` lists everything missing or malformed."""
    if path is None or str(path).strip() == "":
        raise GuidanceModelError(
            "guidance.model_path is not set: name a local folder holding a Zero123-XL or "
            "Stable-Zero123 model in the diffusers layout (nothing is ever downloaded)"
        )
    root = Path(path).expanduser()
    if not root.is_dir():
        raise GuidanceModelError(f"guidance model folder {str(root)!r} does not exist")
    problems: list[str] = []
    index = _read_json(root, "model_index.json", problems) or {}
    present = [p for p in PROJECTIONS if p in index or (root / p).is_dir()]
    projection = present[0] if present else PROJECTIONS[0]
    if not present:
        problems.append(f"missing the camera projection ({' or '.join(PROJECTIONS)}/)")
    for comp, names in (
        ("image_encoder", CLIP_WEIGHTS),
        ("vae", MODEL_WEIGHTS),
        ("unet", MODEL_WEIGHTS),
        (projection, MODEL_WEIGHTS),
    ):
        if not (root / comp).is_dir():
            if comp != projection or present:
                problems.append(f"missing {comp}/")
            continue
        if comp != projection:
            _read_json(root, f"{comp}/config.json", problems)
        if not _has_weights(root / comp, names, variants=True):
            problems.append(f"missing {comp}/ weights ({' or '.join(names)})")
    _read_json(root, "scheduler/scheduler_config.json", problems)
    _read_json(root, "feature_extractor/preprocessor_config.json", problems)
    if problems:
        raise GuidanceModelError(
            f"guidance model folder {str(root)!r} is not a usable Zero123 diffusers folder: "
            + "; ".join(dict.fromkeys(problems))
        )
    return ModelLayout(root, projection)
