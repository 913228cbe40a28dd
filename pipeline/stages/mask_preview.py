"""The mask preview: sampled input frames with the found mask's outline, written right after
preprocess (``preprocess/mask_preview.png``, announced as an artifact) so a user sees early
whether the object was found, before any 3D work."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import ndimage

OUTLINE_RGB = (0.1, 1.0, 0.25)


def _fit(img: np.ndarray, height: int) -> np.ndarray:
    import cv2

    h, w = img.shape[:2]
    width = max(1, round(w * height / h))
    interp = cv2.INTER_AREA if height < h else cv2.INTER_LINEAR
    return cv2.resize(img, (width, height), interpolation=interp)


def mask_preview(
    frames: Sequence[np.ndarray],
    alphas: Sequence[np.ndarray],
    *,
    max_tiles: int = 8,
    columns: int = 4,
    tile_height: int = 180,
    box: tuple[int, int, int, int] | None = None,
    box_frame: int = 0,
    fg_points: Sequence[tuple[int, int]] = (),
    bg_points: Sequence[tuple[int, int]] = (),
) -> np.ndarray:
    """float32 [H, W, 3] grid: up to ``max_tiles`` evenly spaced frames, the background dimmed,
    the mask outline in green, the prompt (if any) on its frame: the box in orange,
    foreground points as white dots, background points as red dots."""
    import cv2

    if len(frames) != len(alphas) or not frames:
        raise ValueError(f"need one alpha per frame, got {len(frames)} frames, {len(alphas)}")
    n = len(frames)
    pick = sorted({int(round(i)) for i in np.linspace(0, n - 1, min(max_tiles, n))})
    prompted = box is not None or fg_points or bg_points
    if prompted and 0 <= box_frame < n and box_frame not in pick:
        pick = sorted({*pick[1:], box_frame})
    tiles = []
    for i in pick:
        f = frames[i][..., :3]
        rgb = f.astype(np.float32) / 255.0 if f.dtype == np.uint8 else f.astype(np.float32)
        a = np.asarray(alphas[i], np.float32)
        h = rgb.shape[0]
        scale = tile_height / h
        rgb_s = _fit(rgb, tile_height)
        a_s = _fit(a, tile_height)
        inside = a_s > 0.5
        out = rgb_s * (0.4 + 0.6 * inside[..., None])
        edge = inside ^ ndimage.binary_erosion(inside, iterations=2, border_value=1)
        out[edge] = OUTLINE_RGB
        out8 = np.ascontiguousarray(np.clip(out * 255.0 + 0.5, 0, 255).astype(np.uint8))
        if box is not None and i == box_frame:
            x0, y0, x1, y1 = (int(round(v * scale)) for v in box)
            cv2.rectangle(out8, (x0, y0), (x1 - 1, y1 - 1), (255, 140, 0), 1)
        if i == box_frame:
            for pts, colour in ((fg_points, (255, 255, 255)), (bg_points, (255, 40, 40))):
                for x, y in pts:
                    c = (int(round(x * scale)), int(round(y * scale)))
                    cv2.circle(out8, c, 3, colour, -1, cv2.LINE_AA)
        cv2.putText(
            out8, f"{i}", (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA
        )
        tiles.append(out8.astype(np.float32) / 255.0)
    width = max(t.shape[1] for t in tiles)
    cols = min(columns, len(tiles))
    rows = -(-len(tiles) // cols)
    grid = np.zeros((rows * tile_height, cols * width, 3), np.float32)
    for j, t in enumerate(tiles):
        r, c = divmod(j, cols)
        grid[r * tile_height : (r + 1) * tile_height, c * width : c * width + t.shape[1]] = t
    return grid
