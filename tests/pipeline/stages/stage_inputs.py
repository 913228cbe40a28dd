"""Synthetic test inputs: a textured ellipse moving over a uniform background, with its
ground-truth masks, written as videos, GIFs, image folders and zips."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

BG = (40, 120, 200)


def frames(
    n: int = 12, h: int = 120, w: int = 160, bg=BG, ring: bool = False, seed: int = 0
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(RGB uint8 frames, GT boolean masks): an ellipse (or ring) with a warm texture."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    imgs, masks = [], []
    for t in range(n):
        cx, cy = w * (0.42 + 0.12 * t / max(n - 1, 1)), h * 0.5
        rx, ry = 0.22 * w, 0.28 * h
        r2 = ((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2
        m = r2 < 1.0
        if ring:
            m &= r2 > 0.3
        img = np.empty((h, w, 3), np.uint8)
        img[:] = bg
        tex = np.stack(
            [
                200 + 40 * np.sin(xx / 5.0),
                90 + 60 * np.cos(yy / 4.0),
                np.full_like(xx, 30.0),
            ],
            -1,
        )
        img[m] = np.clip(tex[m], 0, 255).astype(np.uint8)
        noise = rng.normal(0, 2.0, img.shape)
        img = np.clip(img.astype(np.float64) + noise, 0, 255).astype(np.uint8)
        imgs.append(img)
        masks.append(m)
    return imgs, masks


def rgba_frames(n: int = 12, h: int = 120, w: int = 160) -> tuple[list[np.ndarray], list]:
    imgs, masks = frames(n, h, w)
    out = []
    for img, m in zip(imgs, masks):
        a = np.where(m, 255, 0).astype(np.uint8)
        out.append(np.dstack([img, a]))
    return out, masks


def write_cv2_video(path: Path, imgs: list[np.ndarray], fourcc: str, fps: float = 24.0) -> Path:
    import cv2

    h, w = imgs[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    assert vw.isOpened(), f"cv2 cannot write {fourcc} to {path.suffix}"
    for img in imgs:
        vw.write(np.ascontiguousarray(img[..., ::-1]))
    vw.release()
    return path


def write_av_video(
    path: Path, imgs: list[np.ndarray], codec: str, pix_fmt: str, fps: int = 24
) -> Path:
    import av

    h, w = imgs[0].shape[:2]
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=fps)
        s.width, s.height, s.pix_fmt = w, h, pix_fmt
        fmt = "rgba" if imgs[0].shape[2] == 4 else "rgb24"
        for img in imgs:
            for pkt in s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format=fmt)):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    return path


def write_gif(path: Path, imgs: list[np.ndarray], duration_ms: int = 50) -> Path:
    from PIL import Image

    ims = [Image.fromarray(i) for i in imgs]
    if imgs[0].shape[2] == 4:
        ims = [_rgba_to_p(i) for i in imgs]
        ims[0].save(
            path,
            save_all=True,
            append_images=ims[1:],
            duration=duration_ms,
            loop=0,
            transparency=255,
            disposal=2,
        )
    else:
        ims[0].save(path, save_all=True, append_images=ims[1:], duration=duration_ms, loop=0)
    return path


def _rgba_to_p(rgba: np.ndarray):
    from PIL import Image

    im = Image.fromarray(rgba[..., :3]).quantize(colors=255, method=Image.Quantize.MEDIANCUT)
    p = np.asarray(im).copy()
    p[rgba[..., 3] < 128] = 255
    out = Image.fromarray(p, mode="P")
    out.putpalette(im.getpalette()[: 255 * 3] + [0, 0, 0])
    return out


def write_pngs(folder: Path, imgs: list[np.ndarray], ext: str = ".png") -> Path:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    for i, img in enumerate(imgs):
        arr = img[..., [2, 1, 0, 3]] if img.shape[2] == 4 else img[..., ::-1]
        cv2.imwrite(str(folder / f"frame_{i}{ext}"), np.ascontiguousarray(arr))
    return folder


def write_zip(path: Path, folder: Path) -> Path:
    with zipfile.ZipFile(path, "w") as z:
        for p in sorted(folder.iterdir()):
            z.write(p, arcname=f"clip/{p.name}")
    return path


def iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    return float((a & b).sum() / max((a | b).sum(), 1))
