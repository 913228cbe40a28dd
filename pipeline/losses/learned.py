"""Learned evaluation metrics from local weights: LPIPS, CLIP image similarity, FVD features.

Nothing here downloads anything: each metric is built from a local path the operator
registers (``evaluate.lpips_path``, ``evaluate.clip_path``, ``evaluate.fvd_path``), and a
missing or unreadable path is :class:`LearnedMetricUnavailable` (the evaluate stage then
reports the metric as absent with that reason). The weight layouts are documented in
docs/evaluation.md ("Metrics (evaluate stage)").

- :class:`Lpips` — LPIPS v0.1 with the AlexNet trunk (Zhang et al. 2018): the five ReLU
  outputs of AlexNet's feature trunk, each unit-normalised over channels, squared
  differences weighted by the five learned 1x1 heads, spatial means summed. The folder
  holds ``lpips_alex.pt`` (one state dict: ``features.{0,3,6,8,10}.{weight,bias}`` — the
  torchvision AlexNet trunk — and ``lin{0..4}.model.1.weight`` — the LPIPS heads), or the
  two original files ``alexnet.pth`` (a torchvision AlexNet state dict; only
  ``features.*`` is read) and ``alex.pth`` (the LPIPS package's heads).
- :class:`ClipImageSimilarity` — cosine similarity of CLIP image embeddings
  (``transformers`` ``CLIPModel`` and ``CLIPImageProcessor`` from a local folder in the
  Hugging Face layout, ``local_files_only``).
- :class:`VideoFeatures` — a TorchScript video feature model (an I3D-like network) loaded
  with ``torch.jit.load``: clips ``[N, 3, T, S, S]`` in [-1, 1] -> features ``[N, D]``;
  ``S`` is the module's ``input_size`` attribute when it has one, else 224.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from pipeline.losses.errors import LossError

LPIPS_FILE = "lpips_alex.pt"
ALEXNET_FILE = "alexnet.pth"
LPIPS_HEADS_FILE = "alex.pth"
ALEX_CHANNELS = (64, 192, 384, 256, 256)
# the LPIPS input scaling: (x - shift) / scale for x in [-1, 1] (ImageNet statistics)
LPIPS_SHIFT = (-0.030, -0.088, -0.188)
LPIPS_SCALE = (0.458, 0.448, 0.450)
FVD_INPUT_SIZE = 224


class LearnedMetricUnavailable(LossError):
    """The weights of a learned metric are missing or do not fit the documented layout."""


def _folder(path: str | Path, what: str) -> Path:
    p = Path(path).expanduser()
    if not p.exists():
        raise LearnedMetricUnavailable(f"{what} weights {str(p)!r} do not exist")
    return p


def _to_nchw(images: np.ndarray | Tensor, device: torch.device) -> Tensor:
    """[H, W, 3] or [B, H, W, 3] in [0, 1] -> [B, 3, H, W] float32 on ``device``."""
    t = images if isinstance(images, Tensor) else torch.from_numpy(np.asarray(images))
    t = t.to(device, torch.float32)
    if t.ndim == 3:
        t = t[None]
    if t.ndim != 4 or t.shape[-1] != 3:
        raise LossError(f"images must be [H, W, 3] or [B, H, W, 3], got {tuple(t.shape)}")
    return t.permute(0, 3, 1, 2)


# -- LPIPS --------------------------------------------------------------------------------
class Lpips(nn.Module):
    """LPIPS (AlexNet, v0.1). Module layout = the state-dict layout: ``features`` is
    torchvision's AlexNet trunk (Conv-ReLU-Pool ×2, Conv-ReLU ×3), ``lin{k}.model.1`` the
    k-th head (a bias-free 1x1 conv; index 0 is the dropout slot of the original)."""

    def __init__(self) -> None:
        super().__init__()
        c = ALEX_CHANNELS
        self.features = nn.Sequential(
            nn.Conv2d(3, c[0], 11, stride=4, padding=2),
            nn.ReLU(),
            nn.MaxPool2d(3, 2),
            nn.Conv2d(c[0], c[1], 5, padding=2),
            nn.ReLU(),
            nn.MaxPool2d(3, 2),
            nn.Conv2d(c[1], c[2], 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(c[2], c[3], 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(c[3], c[4], 3, padding=1),
            nn.ReLU(),
        )
        for k, ch in enumerate(c):
            head = nn.Module()
            head.model = nn.Sequential(nn.Identity(), nn.Conv2d(ch, 1, 1, bias=False))
            self.add_module(f"lin{k}", head)
        self.register_buffer("shift", torch.tensor(LPIPS_SHIFT).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("scale", torch.tensor(LPIPS_SCALE).view(1, 3, 1, 1), persistent=False)

    TAPS = (1, 4, 7, 9, 11)  # the ReLU outputs of the trunk

    def _taps(self, x: Tensor) -> list[Tensor]:
        out = []
        h = (x - self.shift) / self.scale
        for i, layer in enumerate(self.features):
            h = layer(h)
            if i in self.TAPS:
                out.append(h / (torch.sqrt((h * h).sum(1, keepdim=True)) + 1e-10))
        return out

    def forward(self, a: Tensor, b: Tensor) -> Tensor:
        """Distances [B] of image batches ``a``, ``b`` [B, 3, H, W] in [-1, 1]."""
        fa, fb = self._taps(a), self._taps(b)
        total = torch.zeros(a.shape[0], device=a.device)
        for k, (x, y) in enumerate(zip(fa, fb)):
            head = getattr(self, f"lin{k}").model
            total = total + head((x - y) ** 2).mean(dim=(1, 2, 3))
        return total

    @classmethod
    def load(cls, path: str | Path, device: torch.device | str = "cpu") -> Lpips:
        """From a folder (or the merged file itself) in the module docstring's layout."""
        p = _folder(path, "LPIPS")
        merged = p / LPIPS_FILE if p.is_dir() else p
        try:
            if merged.is_file():
                state = torch.load(merged, map_location="cpu", weights_only=True)
            elif (p / ALEXNET_FILE).is_file() and (p / LPIPS_HEADS_FILE).is_file():
                trunk = torch.load(p / ALEXNET_FILE, map_location="cpu", weights_only=True)
                heads = torch.load(p / LPIPS_HEADS_FILE, map_location="cpu", weights_only=True)
                state = {k: v for k, v in trunk.items() if k.startswith("features.")} | heads
            else:
                raise LearnedMetricUnavailable(
                    f"LPIPS folder {str(p)!r} holds neither {LPIPS_FILE} nor "
                    f"{ALEXNET_FILE} + {LPIPS_HEADS_FILE}"
                )
            net = cls()
            net.load_state_dict(state, strict=True)
        except (OSError, RuntimeError, KeyError, TypeError, AttributeError) as exc:
            raise LearnedMetricUnavailable(f"LPIPS weights in {str(p)!r}: {exc}") from exc
        return net.to(device).eval()

    @torch.no_grad()
    def distance(self, pred: np.ndarray | Tensor, target: np.ndarray | Tensor) -> list[float]:
        """LPIPS of each image pair ([H, W, 3] or [B, H, W, 3] in [0, 1]); 0 = identical."""
        dev = self.shift.device
        a, b = _to_nchw(pred, dev), _to_nchw(target, dev)
        if a.shape != b.shape:
            raise LossError(f"pred {tuple(a.shape)} and target {tuple(b.shape)} differ")
        return [float(d) for d in self(a * 2 - 1, b * 2 - 1).cpu()]


# -- CLIP ---------------------------------------------------------------------------------
class ClipImageSimilarity:
    """Cosine similarity of CLIP image embeddings (``get_image_features``)."""

    def __init__(self, model, processor, device: torch.device) -> None:
        self.model, self.processor, self.device = model, processor, device

    @classmethod
    def load(cls, path: str | Path, device: torch.device | str = "cpu") -> ClipImageSimilarity:
        p = _folder(path, "CLIP")
        try:
            from transformers import CLIPImageProcessor, CLIPModel

            model = CLIPModel.from_pretrained(str(p), local_files_only=True)
            processor = CLIPImageProcessor.from_pretrained(str(p), local_files_only=True)
        except ImportError as exc:
            raise LearnedMetricUnavailable(f"CLIP needs transformers: {exc}") from exc
        except (OSError, ValueError, KeyError) as exc:
            raise LearnedMetricUnavailable(f"CLIP folder {str(p)!r}: {exc}") from exc
        dev = torch.device(device)
        return cls(model.to(dev).eval(), processor, dev)

    @torch.no_grad()
    def embed(self, images: list[np.ndarray]) -> Tensor:
        """Unit image embeddings [B, D] of RGB images [H, W, 3] in [0, 1]."""
        u8 = [np.clip(np.round(np.asarray(i) * 255.0), 0, 255).astype(np.uint8) for i in images]
        pix = self.processor(images=u8, return_tensors="pt")["pixel_values"].to(self.device)
        out = self.model.get_image_features(pixel_values=pix)
        emb = out if isinstance(out, Tensor) else out.pooler_output  # newer transformers
        return torch.nn.functional.normalize(emb.float(), dim=-1)

    def similarity(self, pred: list[np.ndarray], target: list[np.ndarray]) -> list[float]:
        """Per pair, the cosine of the two images' embeddings (1 = the same embedding)."""
        if len(pred) != len(target):
            raise LossError(f"{len(pred)} predicted images but {len(target)} targets")
        a, b = self.embed(pred), self.embed(target)
        return [float(c) for c in (a * b).sum(-1).cpu()]


# -- FVD features -------------------------------------------------------------------------
class VideoFeatures:
    """A TorchScript clip feature model (the FVD network)."""

    def __init__(self, module, device: torch.device) -> None:
        self.module, self.device = module, device
        self.size = int(getattr(module, "input_size", FVD_INPUT_SIZE))

    @classmethod
    def load(cls, path: str | Path, device: torch.device | str = "cpu") -> VideoFeatures:
        p = _folder(path, "FVD")
        if p.is_dir():
            files = sorted(p.glob("*.pt")) + sorted(p.glob("*.pth"))
            if len(files) != 1:
                raise LearnedMetricUnavailable(
                    f"FVD folder {str(p)!r} must hold exactly one TorchScript .pt/.pth file, "
                    f"found {len(files)}"
                )
            p = files[0]
        dev = torch.device(device)
        try:
            with warnings.catch_warnings():  # TorchScript is deprecated, but FVD ships in it
                warnings.simplefilter("ignore", DeprecationWarning)
                module = torch.jit.load(str(p), map_location=dev)
        except (OSError, RuntimeError, ValueError) as exc:
            raise LearnedMetricUnavailable(f"FVD model {str(p)!r}: {exc}") from exc
        return cls(module.eval(), dev)

    @torch.no_grad()
    def features(self, clips: list[np.ndarray]) -> np.ndarray:
        """Features [N, D] of clips, each [T, H, W, 3] in [0, 1] (resized to the model's
        square input, scaled to [-1, 1])."""
        batch = []
        for clip in clips:
            c = torch.from_numpy(np.asarray(clip, np.float32)).to(self.device)
            if c.ndim != 4 or c.shape[-1] != 3:
                raise LossError(f"a clip must be [T, H, W, 3], got {tuple(c.shape)}")
            c = torch.nn.functional.interpolate(
                c.permute(0, 3, 1, 2), size=(self.size, self.size), mode="bilinear",
                align_corners=False, antialias=True,
            )  # fmt: skip
            batch.append(c.permute(1, 0, 2, 3) * 2 - 1)  # [3, T, S, S]
        out = self.module(torch.stack(batch))
        feats = out[0] if isinstance(out, tuple | list) else out
        return feats.reshape(len(clips), -1).double().cpu().numpy()
