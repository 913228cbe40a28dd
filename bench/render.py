"""Benchmark the CPU renderer against the torch reference (forward and forward+backward).

    .venv/bin/python bench/render.py [--json PATH] [--repeats N] [--threads N]

Each (backend, scene) runs in its own subprocess so that its peak memory (RSS high-water
mark above the level after set-up and a warm-up render of a tiny scene) is its own. Times are
wall-clock medians over ``--repeats`` runs after one warm-up; ``fwd`` builds the autograd
graph as training does, ``fwdbwd`` adds ``backward()`` of a weighted sum of rgb, alpha and
depth. Scene: ``dm4d_render_scenes.sphere_gaussians(n, seed=0, size=SIZE)`` (uniform in
the radius-0.5 ball, std devs ``SIZE·0.6·(V/n)^(1/3)``, opacities U(0.05, 1)) seen from
``orbit_camera(30, 15)``; the object's silhouette is opaque (alpha ~0.9998 inside).
Subprocesses get ``OMP_WAIT_POLICY=PASSIVE`` unless the caller set it.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

SIZES = [(20_000, 128), (50_000, 256), (100_000, 512)]
# The reference needs ~2 µs and ~1 KB per (Gaussian, pixel) pair: skip it where that is
# minutes and gigabytes, unless asked (--reference-everywhere).
REFERENCE_SKIP = {(100_000, 512)}


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def worker(backend: str, n: int, res: int, repeats: int, threads: int, size: float) -> dict:
    import numba
    import torch

    sys.path.insert(
        0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "support")
    )
    from dm4d_render_scenes import sphere_gaussians

    from pipeline.conventions import orbit_camera
    from pipeline.render import render
    from pipeline.structures import Gaussians

    torch.set_num_threads(threads)
    numba.set_num_threads(threads)
    cam = orbit_camera(30.0, 15.0, resolution=res)
    g0 = sphere_gaussians(n, 0, size=size)
    fields = (g0.means, g0.quats_wxyz, g0.scales, g0.opacities, g0.colors)
    weights = [torch.rand(res, res, c, generator=torch.Generator().manual_seed(c)) for c in (3, 1)]

    def step(backward: bool) -> None:
        leaves = [t.clone().requires_grad_(True) for t in fields]
        out = render(Gaussians(*leaves), cam, backend=backend)
        if backward:
            loss = (out.rgb * weights[0]).sum() + ((out.alpha + out.depth) * weights[1]).sum()
            loss.backward()

    tiny = sphere_gaussians(10, 1)
    render(tiny, orbit_camera(0.0, resolution=16), backend=backend)  # load kernels
    rss0 = _rss_mb()
    step(True)  # warm-up, also the memory peak
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - rss0
    times: dict[str, list[float]] = {"fwd": [], "fwdbwd": [], "fwdbwd_cpu": []}
    for _ in range(repeats):
        t0 = time.perf_counter()
        step(False)
        times["fwd"].append(time.perf_counter() - t0)
        t0, c0 = time.perf_counter(), time.process_time()
        step(True)
        times["fwdbwd"].append(time.perf_counter() - t0)
        times["fwdbwd_cpu"].append(time.process_time() - c0)
    med = {k: 1e3 * statistics.median(v) for k, v in times.items()}
    return {
        "backend": backend,
        "n_gaussians": n,
        "resolution": res,
        "fwd_ms": round(med["fwd"], 2),
        "fwdbwd_ms": round(med["fwdbwd"], 2),
        "peak_mb": round(max(peak, 0.0), 1),
        "threads": threads,
        "fwdbwd_cpu_ms": round(med["fwdbwd_cpu"], 2),
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--json", help="write the rows here")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per cell (median)")
    ap.add_argument("--threads", type=int, default=1, help="torch and numba threads")
    ap.add_argument("--size", type=float, default=0.5, help="Gaussian size factor of the scene")
    ap.add_argument("--reference-everywhere", action="store_true")
    ap.add_argument("--worker", nargs=3, metavar=("BACKEND", "N", "RES"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        backend, n, res = args.worker[0], int(args.worker[1]), int(args.worker[2])
        row = worker(backend, n, res, args.repeats, args.threads, args.size)
        print(json.dumps(row))
        return

    env = dict(os.environ, NUMBA_NUM_THREADS=str(max(args.threads, 1)))
    # OpenMP threads that spin-wait between parallel regions (torch's and numba's share
    # libgomp) make several threads far slower than one on an oversubscribed machine.
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    rows, notes = [], []
    for n, res in SIZES:
        for backend in ("cpu", "reference"):
            if (
                backend == "reference"
                and (n, res) in REFERENCE_SKIP
                and not args.reference_everywhere
            ):
                notes.append(f"reference skipped at {n} Gaussians, {res}²: minutes and GBs per run")
                continue
            cmd = [sys.executable, __file__, "--worker", backend, str(n), str(res)]
            cmd += ["--repeats", str(args.repeats), "--threads", str(args.threads)]
            cmd += ["--size", str(args.size)]
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
            if proc.returncode != 0:
                notes.append(f"{backend} {n}@{res}² failed: {proc.stderr.strip()[-300:]}")
                continue
            rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))

    by = {(r["backend"], r["n_gaussians"], r["resolution"]): r for r in rows}
    print(
        f"threads={args.threads} repeats={args.repeats} size={args.size} "
        f"OMP_WAIT_POLICY={env['OMP_WAIT_POLICY']} "
        f"(wall-clock medians; the machine may be shared: see load)"
    )
    hdr = (
        f"{'backend':<10} {'N':>7} {'res':>5} {'fwd ms':>9} {'fwd+bwd ms':>11} "
        f"{'cpu-time ms':>11} {'peak MB':>8} {'ref/cpu':>8} {'load':>5}"
    )
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        ratio = ""
        cpu = by.get(("cpu", r["n_gaussians"], r["resolution"]))
        if r["backend"] == "reference" and cpu:
            ratio = f"{r['fwdbwd_ms'] / cpu['fwdbwd_ms']:.1f}x"
        print(
            f"{r['backend']:<10} {r['n_gaussians']:>7} {r['resolution']:>4}² "
            f"{r['fwd_ms']:>9.1f} {r['fwdbwd_ms']:>11.1f} {r['fwdbwd_cpu_ms']:>11.1f} "
            f"{r['peak_mb']:>8.1f} {ratio:>8} {r['load_avg_1min']:>5.2f}"
        )
    for note in notes:
        print("note:", note)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
