"""Benchmark of the streaming USD writer (issue 6 acceptance numbers).

Writes a synthetic result -- by default 60 frames x 20,000 vertices (40,000 faces) x
120,000 Gaussians (3 per face) -- to .usdc with :func:`pipeline.export.write_usd`, frames
generated lazily so the benchmark never holds them all, and reports:

- ``seconds``: the writer's own wall time (streaming + saving + the validation pass),
  without the time spent inside the synthetic frame generator (reported separately);
- ``usdc_mb``: the file size in MB (10^6 bytes);
- ``peak_mb``: the peak increase of the process's resident set (VmRSS, sampled every 5 ms)
  over its value just before writing. It includes file-backed pages the validation pass
  maps while reading the file back; ``peak_anon_mb`` is the anonymous part only, and
  ``tracemalloc_peak_mb`` the peak of Python/numpy allocations.

Targets (issue 6): seconds < 10, usdc_mb < 400, peak_mb < 1024.

    .venv/bin/python bench/export.py [--json PATH] [--glb] [--usdz]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import threading
import time
import tracemalloc
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "support"))  # test scenes

from dm4d_export_examples import synthetic_stream  # noqa: E402

from pipeline.export import FrameStream, write_glb, write_usd, write_usdz


def _status_mb() -> dict[str, float]:
    out = {}
    with open("/proc/self/status") as f:
        for line in f:
            key = line.split(":", 1)[0]
            if key in ("VmRSS", "RssAnon", "RssFile"):
                out[key] = int(line.split()[1]) / 1024.0
    return out


class _PeakSampler(threading.Thread):
    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.base = _status_mb()
        self.peak = dict(self.base)
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            for k, v in _status_mb().items():
                self.peak[k] = max(self.peak[k], v)
            time.sleep(0.005)

    def increase(self, key: str) -> float:
        return self.peak[key] - self.base[key]


class _Timed:
    """Wraps the frame iterator to measure the time spent generating frames."""

    def __init__(self, frames) -> None:
        self.it = iter(frames)
        self.seconds = 0.0

    def __iter__(self):
        return self

    def __next__(self):
        t = time.perf_counter()
        try:
            return next(self.it)
        finally:
            self.seconds += time.perf_counter() - t


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="also write the numbers here")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--rings", type=int, default=100, help="torus rings (V = rings*segments)")
    ap.add_argument("--segments", type=int, default=200)
    ap.add_argument("--per-face", type=int, default=3)
    ap.add_argument("--out", type=Path, help="folder for the files (default: a temp folder)")
    ap.add_argument("--glb", action="store_true", help="also time write_glb")
    ap.add_argument("--usdz", action="store_true", help="also time write_usdz")
    ap.add_argument(
        "--no-tracemalloc", action="store_true", help="skip the second (tracemalloc) pass"
    )
    ap.add_argument(
        "--threads", type=int, default=1, help="torch threads (1: no spin-waiting on shared CPUs)"
    )
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    out = args.out or Path(tempfile.mkdtemp(prefix="dm4d-bench-export-"))
    out.mkdir(parents=True, exist_ok=True)
    src = synthetic_stream(
        n_frames=args.frames, rings=args.rings, segments=args.segments, per_face=args.per_face
    )
    s = src.static

    # pass 1: time and resident memory, without tracemalloc (it slows numpy/torch a lot)
    timed = _Timed(src.frames)
    sampler = _PeakSampler()
    maxrss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    sampler.start()
    t0 = time.perf_counter()
    written = write_usd(FrameStream(s, timed, args.frames), out / "result.usdc")
    total = time.perf_counter() - t0
    sampler.stop.set()
    sampler.join()
    maxrss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    # pass 2: peak of Python-level (numpy, torch CPU) allocations while streaming
    py_peak = float("nan")
    if not args.no_tracemalloc:
        again = synthetic_stream(
            n_frames=args.frames, rings=args.rings, segments=args.segments, per_face=args.per_face
        )
        tracemalloc.start()
        write_usd(again, out / "result_tracemalloc.usdc")
        _, py_peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        (out / "result_tracemalloc.usdc").unlink()

    res = {
        "frames": args.frames,
        "verts": s.n_verts,
        "faces": s.n_faces,
        "gaussians": s.n_gaussians,
        "seconds": round(total - timed.seconds, 3),
        "generate_seconds": round(timed.seconds, 3),
        "seconds_with_generation": round(total, 3),
        "usdc_mb": round(written.size_bytes / 1e6, 1),
        "peak_mb": round(sampler.increase("VmRSS"), 1),
        "peak_anon_mb": round(sampler.increase("RssAnon"), 1),
        "tracemalloc_peak_mb": round(py_peak / 2**20, 1),
        "maxrss_increase_mb": round(max(0.0, maxrss1 - maxrss0), 1),
        "cpu_count": os.cpu_count(),
        "torch_threads": args.threads,
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    if args.glb:
        t = time.perf_counter()
        g = write_glb(
            synthetic_stream(
                n_frames=args.frames,
                rings=args.rings,
                segments=args.segments,
                per_face=args.per_face,
            ),
            out / "result.glb",
        )
        res["glb_seconds_with_generation"] = round(time.perf_counter() - t, 3)
        res["glb_mb"] = round(g.size_bytes / 1e6, 1)
    if args.usdz:
        t = time.perf_counter()
        z = write_usdz(written.path)
        res["usdz_seconds"] = round(time.perf_counter() - t, 3)
        res["usdz_mb"] = round(z.stat().st_size / 1e6, 1)

    ok = res["seconds"] < 10 and res["usdc_mb"] < 400 and res["peak_mb"] < 1024
    print(f"{'metric':<28}{'value':>12}")
    for k, v in res.items():
        print(f"{k:<28}{v:>12}")
    print(f"targets (seconds < 10, usdc_mb < 400, peak_mb < 1024): {'met' if ok else 'MISSED'}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2) + "\n")
    if not args.out:
        for p in out.iterdir():
            p.unlink()
        out.rmdir()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
