"""Long 2D tracks from chained dense flow, with drift correction, occlusion flags and
re-seeding.

For frames I_0..I_{T-1} with foreground masks:

1. **Seeds**: pixel centres on a ``stride`` grid inside the reference frame's mask, eroded
   by ``erode_px`` (boundary pixels mix object and background in the flow).
2. **Chaining**: forward flow F_t (I_t -> I_{t+1}) and backward flow B_t (I_{t+1} -> I_t);
   a track at p moves to q = p + F_t(p) (bilinear). It passes the forward-backward check when
   ‖F_t(p) + B_t(q)‖ <= ``fb_abs`` + ``fb_rel``·‖F_t(p)‖, and it must land inside the eroded
   mask of frame t+1. A track that fails is flagged not visible from then on (occluded, turned
   away or lost); it is not revived.
3. **Drift correction** (``anchor``): a chain of T flows accumulates sub-pixel errors. For
   every frame the tracker also matches the seed frame directly against frame t (DIS
   initialised with the chained field, so it searches near the chained answer) and takes
   the direct match where it lies within ``anchor_max_px`` of the chained one and passes its
   own forward-backward check; elsewhere the chained position stands (large appearance
   changes, e.g. a part turned far from its seed pose).
4. **Re-seeding** (``reseed``): after each frame, grid cells of the eroded mask with no
   live track get new tracks starting there (``start`` = that frame); they are chained the
   same way (anchored to their own seed frame).
5. **Revival** (``revive``): from the third frame on, reference tracks that were lost are
   looked for again by a direct reference -> frame match (dense flow, forward-backward
   checked, inside the mask, off motion boundaries): a part that turned away and came back,
   or an occluder that moved on, gives its points back.
6. **Confidence** per track and frame: exp(−½ (e/``sigma_px``)²) with e the larger of the
   step's forward-backward error and the chained-vs-direct disagreement; 0 where not visible.

Positions use the pixel-centre convention (pixel (i, j) covers [j, j+1) x [i, i+1), centre
(j + ½, i + ½)); x right, y down.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.tracking.errors import TrackingError
from pipeline.tracking.flow import (
    FLOW_IMAGES,
    FLOW_METHODS,
    ChromaMap,
    FlowImage,
    FlowMethod,
    choose_image,
    dense_flow,
    fit_chroma_map,
    sample_bilinear,
)


@dataclass(frozen=True)
class TrackParams:
    """How tracks are made (the tracks stage builds this from ``TracksConfig``)."""

    method: FlowMethod = "dis"
    image: FlowImage = "auto"  # the flow's channel (flow.choose_image for auto; chroma_pca:
    # flow.fit_chroma_map on this video)
    stride: int = 4  # seed spacing (px)
    erode_px: int = 2  # seeds and live tracks stay this far inside the mask
    fb_abs: float = 1.0  # forward-backward threshold (px) ...
    fb_rel: float = 0.05  # ... plus this fraction of the step's motion
    anchor: bool = True  # drift correction against the seed frame
    anchor_max_px: float = 3.0
    reseed: bool = True
    fill_background: bool = True  # flow on frames whose backdrop is the nearest object colour
    predict: bool = True  # start each step's DIS flow from the previous step's (constant velocity)
    revive: bool = True  # re-find lost reference tracks by direct reference -> frame matches
    sigma_px: float = 1.0  # confidence scale
    boundary: float = 1.0  # motion-boundary threshold (px²/px²; 0 = off), see _motion_boundary
    max_tracks: int = 50_000

    def __post_init__(self) -> None:
        if self.method not in FLOW_METHODS:
            raise TrackingError(f"method must be one of {FLOW_METHODS}, got {self.method!r}")
        if self.image not in FLOW_IMAGES:
            raise TrackingError(f"image must be one of {FLOW_IMAGES}, got {self.image!r}")
        if self.stride < 1 or self.erode_px < 0 or self.max_tracks < 1:
            raise TrackingError(
                f"stride >= 1, erode_px >= 0 and max_tracks >= 1 needed, got {self.stride}, "
                f"{self.erode_px}, {self.max_tracks}"
            )
        if not (self.fb_abs > 0 and self.fb_rel >= 0 and self.sigma_px > 0):
            raise TrackingError("fb_abs and sigma_px must be > 0 and fb_rel >= 0")


@dataclass(frozen=True)
class Tracks2D:
    """M tracks over T frames (numpy). ``xy`` is NaN where a track is not defined (before
    its start frame, after it died)."""

    xy: np.ndarray  # float32 [T, M, 2]
    visible: np.ndarray  # bool [T, M]
    confidence: np.ndarray  # float32 [T, M], 0 where not visible
    start: np.ndarray  # int32 [M], the frame each track was seeded in

    @property
    def n_tracks(self) -> int:
        return int(self.start.shape[0])

    @property
    def n_frames(self) -> int:
        return int(self.xy.shape[0])


def _eroded(mask: np.ndarray, px: int) -> np.ndarray:
    import cv2

    m = (mask > 0.5).astype(np.uint8)
    if px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
        m = cv2.erode(m, k)
    return m.astype(bool)


def seed_points(mask: np.ndarray, stride: int, erode_px: int = 0) -> np.ndarray:
    """Pixel centres [M, 2] on a ``stride`` grid inside ``mask`` (eroded by ``erode_px``)."""
    inside = _eroded(mask, erode_px)
    off = stride // 2
    ys, xs = np.nonzero(inside[off::stride, off::stride])
    return np.stack([xs * stride + off + 0.5, ys * stride + off + 0.5], 1).astype(np.float64)


def _motion_boundary(flow: np.ndarray, thresh: float) -> np.ndarray:
    """Where the flow changes fast: ‖∇u‖² + ‖∇v‖² > 0.01 ‖F‖² + ``thresh`` (the test of
    Sundaram, Brox and Keutzer, ECCV 2010, whose constant 0.002 also stops tracks on smoothly
    rotating surfaces; 1.0 keeps most of those and still stops at occluding edges, where the flow
    jumps by pixels within a pixel or two). A point there is about to be covered by, or to
    slide off, a part that moves differently, and its flow mixes the two."""
    import cv2

    g = 0.0
    for c in range(2):
        gx = cv2.Sobel(flow[..., c], cv2.CV_32F, 1, 0, ksize=1)
        gy = cv2.Sobel(flow[..., c], cv2.CV_32F, 0, 1, ksize=1)
        g = g + gx * gx + gy * gy
    return g > 0.01 * (flow * flow).sum(-1) + thresh


def _ncc(a: np.ndarray, pa: np.ndarray, b: np.ndarray, pb: np.ndarray, r: int = 3) -> np.ndarray:
    """Normalised cross-correlation of (2r+1)² patches of images ``a`` at ``pa`` and ``b`` at
    ``pb`` (bilinear samples), one value per point; 0 for flat patches."""
    oy, ox = np.mgrid[-r : r + 1, -r : r + 1]
    off = np.stack([ox.ravel(), oy.ravel()], 1).astype(np.float64)  # [P, 2]
    n = len(pa)
    sa = sample_bilinear(a, (pa[:, None] + off[None]).reshape(-1, 2)).reshape(n, -1)
    sb = sample_bilinear(b, (pb[:, None] + off[None]).reshape(-1, 2)).reshape(n, -1)
    sa = sa - sa.mean(1, keepdims=True)
    sb = sb - sb.mean(1, keepdims=True)
    den = np.sqrt((sa * sa).sum(1) * (sb * sb).sum(1))
    return np.where(den > 1e-6, (sa * sb).sum(1) / np.maximum(den, 1e-6), 0.0)


def _inside(mask_e: np.ndarray, xy: np.ndarray) -> np.ndarray:
    h, w = mask_e.shape
    ok = (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
    j = np.clip(xy[:, 0].astype(np.int64), 0, w - 1)
    i = np.clip(xy[:, 1].astype(np.int64), 0, h - 1)
    return ok & mask_e[i, j]


def _check_inputs(rgb: np.ndarray, masks: np.ndarray) -> None:
    if rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise TrackingError(f"rgb must have shape (T, H, W, 3), got {tuple(rgb.shape)}")
    if masks.shape != rgb.shape[:3]:
        raise TrackingError(
            f"masks must have shape {tuple(rgb.shape[:3])} (T, H, W), got {tuple(masks.shape)}"
        )


class _Anchor:
    """Dense map from a seed frame's pixels to their chained positions in the current frame,
    corrected by direct seed-frame -> current-frame matches."""

    def __init__(self, h: int, w: int) -> None:
        gy, gx = np.mgrid[0:h, 0:w].astype(np.float32)
        self.grid = np.stack([gx + 0.5, gy + 0.5], -1)  # [H, W, 2]
        self.disp = np.zeros((h, w, 2), np.float32)  # seed frame pixel -> current frame

    def advance(self, fwd: np.ndarray) -> None:
        pos = (self.grid + self.disp).reshape(-1, 2)
        step = sample_bilinear(fwd, pos).reshape(self.disp.shape)
        self.disp = self.disp + step.astype(np.float32)


def track_points(
    rgb: np.ndarray,
    masks: np.ndarray,
    params: TrackParams = TrackParams(),
    ref_frame: int = 0,
) -> Tracks2D:
    """Tracks over all frames of ``rgb`` (float [0, 1] or uint8, [T, H, W, 3]) inside
    ``masks`` ([T, H, W], > 0.5 is foreground), seeded on ``ref_frame`` (frames before it
    are not tracked backwards; the pipeline's reference frame is 0)."""
    import cv2

    _check_inputs(rgb, masks)
    T, H, W = masks.shape
    if not 0 <= ref_frame < T:
        raise TrackingError(f"ref_frame must be in [0, {T}), got {ref_frame}")
    p = params
    image: str | ChromaMap = p.image
    if p.image == "auto":
        image = choose_image(rgb[ref_frame], masks[ref_frame])
    elif p.image == "chroma_pca":
        image = fit_chroma_map(rgb, masks)

    plain: dict[tuple[int, int], np.ndarray] = {}  # flows without an initial field
    seen = rgb
    if p.fill_background:
        from pipeline.tracking.flow import fill_background

        seen = np.stack([fill_background(x, m) for x, m in zip(rgb, masks)])

    def flow(a: int, b: int, init: np.ndarray | None = None) -> np.ndarray:
        """Flow from frame a to frame b; the ones without ``init`` are computed once (the
        anchor's and the revival's backward matches are the same)."""
        if init is not None:
            return dense_flow(seen[a], seen[b], p.method, init=init, image=image)
        if (a, b) not in plain:
            plain[(a, b)] = dense_flow(seen[a], seen[b], p.method, image=image)
        return plain[(a, b)]

    mask_e = [_eroded(m, p.erode_px) for m in masks]

    seeds = seed_points(masks[ref_frame], p.stride, p.erode_px)[: p.max_tracks]
    xy_cols: list[np.ndarray] = []  # per track: [T, 2]
    vis_cols: list[np.ndarray] = []
    conf_cols: list[np.ndarray] = []
    start: list[int] = []

    def new_tracks(frame: int, pts: np.ndarray) -> np.ndarray:
        ids = np.arange(len(xy_cols), len(xy_cols) + len(pts))
        for q in pts:
            xy = np.full((T, 2), np.nan, np.float32)
            xy[frame] = q
            vis = np.zeros(T, bool)
            vis[frame] = True
            conf = np.zeros(T, np.float32)
            conf[frame] = 1.0
            xy_cols.append(xy)
            vis_cols.append(vis)
            conf_cols.append(conf)
            start.append(frame)
        return ids

    from pipeline.tracking.flow import flow_image

    chan = [flow_image(x, image).astype(np.float32) for x in rgb] if p.revive else []

    def revive(frame: int, alive: np.ndarray) -> np.ndarray:
        """Lost reference tracks found again in ``frame`` by a direct match from the
        reference frame (a part that turned away and back, an occluder that moved on):
        forward-backward consistent, inside the mask, off motion boundaries."""
        live = set(alive.tolist())
        lost = np.array([i for i in ref_ids if i not in live], np.int64)
        if len(lost) == 0:
            return lost
        direct = flow(ref_frame, frame)
        back = flow(frame, ref_frame)
        s = seed_of(lost)
        d = sample_bilinear(direct, s)
        q = s + d
        fb = np.linalg.norm(d + sample_bilinear(back, q), axis=1)
        good = (fb <= 0.5 * p.fb_abs) & _inside(mask_e[frame], q)
        good &= _ncc(chan[ref_frame], s, chan[frame], q) >= 0.8
        if p.boundary > 0:
            edge = _motion_boundary(direct, p.boundary).astype(np.float32)
            good &= sample_bilinear(edge, s) < 0.5
        for k in np.nonzero(good)[0]:
            i = int(lost[k])
            xy_cols[i][frame] = q[k]
            vis_cols[i][frame] = True
            conf_cols[i][frame] = float(np.exp(-0.5 * (fb[k] / p.sigma_px) ** 2))
        return lost[good]

    def seed_of(ids: np.ndarray) -> np.ndarray:
        """The seed pixels of tracks ``ids`` (their positions in their start frames)."""
        return np.stack([xy_cols[i][start[i]] for i in ids]).astype(np.float64)

    alive = new_tracks(ref_frame, seeds)
    ref_ids = alive.copy()
    anchors: dict[int, _Anchor] = {ref_frame: _Anchor(H, W)} if p.anchor else {}

    prev_fwd: np.ndarray | None = None
    for t in range(ref_frame, T - 1):
        fwd = prev_fwd = flow(t, t + 1, init=prev_fwd if p.predict else None)
        bwd = flow(t + 1, t)
        for a in anchors.values():
            a.advance(fwd)
        if len(alive) == 0:
            pos = np.zeros((0, 2))
        else:
            pos = np.stack([xy_cols[i][t] for i in alive]).astype(np.float64)
        d = sample_bilinear(fwd, pos) if len(pos) else np.zeros((0, 2))
        q = pos + d
        back = sample_bilinear(bwd, q) if len(q) else np.zeros((0, 2))
        fb = np.linalg.norm(d + back, axis=1)
        ok = (fb <= p.fb_abs + p.fb_rel * np.linalg.norm(d, axis=1)) & _inside(mask_e[t + 1], q)
        if p.boundary > 0 and len(pos):
            edge = _motion_boundary(fwd, p.boundary).astype(np.float32)
            ok &= sample_bilinear(edge, pos) < 0.5
        err = fb.copy()

        if p.anchor and len(alive):
            for frame, a in anchors.items():
                direct = flow(frame, t + 1, init=a.disp)
                back_d = flow(t + 1, frame)
                sel = np.array([start[i] == frame for i in alive])
                if not sel.any():
                    continue
                s = seed_of(alive[sel])
                qd = s + sample_bilinear(direct, s)
                fbd = np.linalg.norm(
                    sample_bilinear(direct, s) + sample_bilinear(back_d, qd), axis=1
                )
                gap = np.linalg.norm(qd - q[sel], axis=1)
                take = (gap <= p.anchor_max_px) & (fbd <= p.fb_abs)
                qs = q[sel]
                qs[take] = qd[take]
                q[sel] = qs
                es = err[sel]
                es[take] = np.maximum(fbd[take], 0.0)
                es[~take] = np.maximum(es[~take], gap[~take])
                err[sel] = es
                # the anchor field follows the direct matches where they are trusted
                agree = np.linalg.norm(direct - a.disp, axis=-1) <= p.anchor_max_px
                a.disp = np.where(agree[..., None], direct, a.disp).astype(np.float32)
            ok &= _inside(mask_e[t + 1], q)

        for k, i in enumerate(alive):
            if ok[k]:
                xy_cols[i][t + 1] = q[k]
                vis_cols[i][t + 1] = True
                conf_cols[i][t + 1] = float(np.exp(-0.5 * (err[k] / p.sigma_px) ** 2))
        alive = alive[ok]

        if p.revive and t + 1 - ref_frame >= 2:
            alive = np.concatenate([alive, revive(t + 1, alive)]).astype(np.int64)

        if p.reseed and len(xy_cols) < p.max_tracks:
            cand = seed_points(masks[t + 1], p.stride, p.erode_px)
            if len(alive):
                live = np.stack([xy_cols[i][t + 1] for i in alive])
                occ = np.zeros((H, W), bool)
                ij = np.clip(np.floor(live).astype(np.int64), 0, [W - 1, H - 1])
                occ[ij[:, 1], ij[:, 0]] = True
                r = max(p.stride // 2, 1)
                k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
                occ = cv2.dilate(occ.astype(np.uint8), k).astype(bool)
                ci = np.floor(cand).astype(np.int64)
                cand = cand[~occ[ci[:, 1], ci[:, 0]]]
            cand = cand[: p.max_tracks - len(xy_cols)]
            if len(cand):
                ids = new_tracks(t + 1, cand)
                alive = np.concatenate([alive, ids])
                if p.anchor:
                    anchors[t + 1] = _Anchor(H, W)
        # anchors with no live track left cost flow computations for nothing
        live_starts = {start[i] for i in alive}
        anchors = {f: a for f, a in anchors.items() if f in live_starts}
        plain.clear()  # every pair of the next step involves frame t + 2

    M = len(xy_cols)
    if M == 0:
        return Tracks2D(
            np.zeros((T, 0, 2), np.float32),
            np.zeros((T, 0), bool),
            np.zeros((T, 0), np.float32),
            np.zeros(0, np.int32),
        )
    return Tracks2D(
        np.stack(xy_cols, 1),
        np.stack(vis_cols, 1),
        np.stack(conf_cols, 1),
        np.asarray(start, np.int32),
    )
