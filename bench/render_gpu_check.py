"""GPU check: gsplat (backend="cuda") against the torch reference on the same scenes.

    .venv/bin/python bench/render_gpu_check.py [--json PATH] [--repeats N]

Needs CUDA and gsplat (gsplat may compile its CUDA extension on first use: minutes). For
each scene it reports the relative L2 difference of rgb/alpha/depth and of the five
gradients (reference run on the same GPU, float64 inside), and median forward /
forward+backward times of both (CUDA-synchronised). Scenes keep opacities <= 0.95 so that
gsplat's alpha clamp (0.999 vs our 0.99) never engages; see docs/render.md.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "support"))  # test scenes
from dm4d_render_scenes import mixed_gaussians, sphere_gaussians  # noqa: E402

from pipeline.conventions import orbit_camera  # noqa: E402
from pipeline.render import render  # noqa: E402
from pipeline.structures import Gaussians  # noqa: E402

FIELDS = ("means", "quats_wxyz", "scales", "opacities", "colors")
SCENES = [
    ("sphere", 20_000, 128),
    ("sphere", 50_000, 256),
    ("sphere", 100_000, 512),
    ("mixed", 20_000, 256),
]


def _scene(kind: str, n: int, res: int):
    cam = orbit_camera(30.0, 15.0, resolution=res)
    if kind == "sphere":
        g = sphere_gaussians(n, 0, size=0.5, opacity_range=(0.05, 0.95))
    else:
        g = mixed_gaussians(n, 1, camera=cam)
        g = Gaussians(g.means, g.quats_wxyz, g.scales, g.opacities.clamp(max=0.95), g.colors)
    return g, cam


def _run(g: Gaussians, cam, backend: str, weights):
    leaves = [getattr(g, f).detach().cuda().clone().requires_grad_(True) for f in FIELDS]
    out = render(Gaussians(*leaves), cam, background=(1.0, 1.0, 1.0), backend=backend)
    loss = (out.rgb * weights[0]).sum() + ((out.alpha + out.depth) * weights[1]).sum()
    loss.backward()
    return out, [leaf.grad for leaf in leaves]


def _time(fn, repeats: int) -> float:
    fn()
    torch.cuda.synchronize()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        torch.cuda.synchronize()
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach().double(), b.detach().double()
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", help="write the rows here")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    from pipeline.render.cuda import gsplat_available

    if not torch.cuda.is_available() or not gsplat_available():
        print("needs CUDA and an importable gsplat; nothing run")
        return 2
    import gsplat

    rows = []
    for kind, n, res in SCENES:
        g, cam = _scene(kind, n, res)
        gen = torch.Generator().manual_seed(0)
        weights = [torch.rand(res, res, c, generator=gen).cuda() for c in (3, 1)]
        ref, ref_g = _run(g, cam, "reference", weights)
        gpu, gpu_g = _run(g, cam, "cuda", weights)
        row = {"scene": kind, "n_gaussians": n, "resolution": res}
        for name in ("rgb", "alpha", "depth"):
            row[f"rel_{name}"] = _rel(getattr(gpu, name), getattr(ref, name))
        for name, a, b in zip(FIELDS, gpu_g, ref_g):
            row[f"rel_grad_{name}"] = _rel(a, b)
        for backend in ("cuda", "reference"):
            leaves = [getattr(g, f).detach().cuda().requires_grad_(True) for f in FIELDS]
            gg = Gaussians(*leaves)
            row[f"{backend}_fwd_ms"] = _time(
                lambda gg=gg, cam=cam, b=backend: render(gg, cam, backend=b), args.repeats
            )
            row[f"{backend}_fwdbwd_ms"] = _time(
                lambda g=g, cam=cam, b=backend, w=weights: _run(g, cam, b, w), args.repeats
            )
        rows.append(row)
        del ref, gpu, ref_g, gpu_g
        torch.cuda.empty_cache()

    print(f"gsplat {gsplat.__version__}, torch {torch.__version__}, {torch.cuda.get_device_name()}")
    hdr = (
        f"{'scene':<7} {'N':>7} {'res':>5} {'rgb':>8} {'alpha':>8} {'depth':>8} {'grad max':>9} "
        f"{'gsplat f/fb ms':>15} {'ref f/fb ms':>15}"
    )
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        gmax = max(r[f"rel_grad_{f}"] for f in FIELDS)
        print(
            f"{r['scene']:<7} {r['n_gaussians']:>7} {r['resolution']:>4}² {r['rel_rgb']:>8.1e} "
            f"{r['rel_alpha']:>8.1e} {r['rel_depth']:>8.1e} {gmax:>9.1e} "
            f"{r['cuda_fwd_ms']:>7.2f}/{r['cuda_fwdbwd_ms']:<7.2f} "
            f"{r['reference_fwd_ms']:>7.1f}/{r['reference_fwdbwd_ms']:<7.1f}"
        )
    print(json.dumps(rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
