"""How the dynamic stage's reference-view objective ranks motions of the twist scene.

The twist scene is the one where the learned result does not halve the Chamfer distance
(docs/dynamic.md). This script asks whether that is the optimiser's fault or the
objective's: on a finished static job of the twist scene it evaluates, for a few frames,

- ``rest``: the rest pose (identity node transforms);
- ``truth``: the ground-truth motion (each node's transform from the scene's analytic
  field, mapped into the pipeline's world with the crop record's ``WorldMap``);
- ``free/rest``: free per-node transforms (no network: quaternion residual + translation
  per node, DQS) after ``--steps`` Adam steps of the stage's own loss from the rest pose;
- ``free/truth``: the same optimisation started at the ground truth;

and prints per row the loss (the stage's weighted total and its reference RGB / mask /
ARAP / track terms, unweighted, and below them the other terms the stage adds: strain,
volume, depth-mean, normal consistency, ...), the reference-view PSNR of that frame, the
Chamfer distance of the deformed mesh to the ground-truth mesh of the frame (ground-truth
units) and the turn of the top quarter of the bar about its axis (degrees; the truth turns
it by up to 180).

If ``free/rest`` reaches a lower loss than ``truth`` without turning, the objective itself
prefers the wrong motion and no optimiser can fix it: the one reference view does not see
the sides and the back that a turn exposes (the paper constrains them with SDS novel-view
guidance, which needs pretrained diffusion weights this build cannot load).

    .venv/bin/python bench/twist_objective.py --job JOB --data DATA [--frames 3,6,9,12]
        [--steps 200] [--json PATH] [--set KEY=VALUE ...]

JOB is a ``dm4d run`` job of ``DATA/ref.mp4`` finished up to ``refine`` (``bench/dynamic.py
--scenes twist --workdir W`` leaves one in ``W/job_twist`` with ``W/data_twist``). Takes
~1 min per frame on one core.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

MAIN_TERMS = ("ref", "mask", "arap", "track")  # the printed columns; the rest on a line below


def _top_turn_deg(rest: np.ndarray, moved: np.ndarray, axis_up: int = 1) -> float:
    """Least-squares turn (degrees) about the up axis of the top quarter of the vertices."""
    y = rest[:, axis_up]
    sel = y > y.min() + 0.75 * (y.max() - y.min())
    a = rest[sel][:, [0, 2]]
    b = moved[sel][:, [0, 2]]
    a = a - a.mean(0)
    b = b - b.mean(0)
    h = a.T @ b
    return float(np.degrees(np.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--job", type=Path, required=True, help="twist job finished up to refine")
    ap.add_argument("--data", type=Path, required=True, help="its dm4d synth folder")
    ap.add_argument("--frames", default="3,6,9,12", help="pipeline frame indices")
    ap.add_argument("--scene", default="twist", help="the synthetic scene of DATA")
    ap.add_argument("--steps", type=int, default=200, help="Adam steps of the free fits")
    ap.add_argument("--lr", type=float, default=3e-3, help="Adam learning rate of the free fits")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", type=Path, help="write the rows as JSON here")
    args = ap.parse_args()

    from pipeline.config import preset
    from pipeline.conventions.rotations import quat_normalize
    from pipeline.deform.transforms import NodeTransforms
    from pipeline.losses.image import psnr
    from pipeline.render import render
    from pipeline.stages import dynamic as dyn
    from pipeline.stages import preprocess, refine
    from pipeline.stages import tracks as tracks_stage
    from pipeline.stages.dynamic_eval import GroundTruth, chamfer
    from pipeline.synthetic import get_scene

    torch.set_num_threads(1)
    config = preset().with_overrides(["dynamic.skinning=dqs", *args.set])
    cfg = config.dynamic
    pre = preprocess.load(args.job / "preprocess")
    ref = refine.load(args.job / "refine")
    truth = GroundTruth.load(args.data)
    wm = truth.world_map(pre.record)
    scene = get_scene(args.scene)
    tracks = None
    if (args.job / "tracks" / "tracks.npz").is_file():
        tracks = tracks_stage.load(args.job / "tracks")
    with tempfile.TemporaryDirectory() as tmp:
        graph, _ = dyn.build_or_load_graph(
            ref.mesh, dyn.graph_config(cfg, config.seed), Path(tmp) / "graph.npz"
        )
    dev = torch.device("cpu")
    rest = dyn.RestModel(ref, graph, cfg, dev)
    objective = dyn.Objective(rest, pre, cfg, dev, tracks)
    g = graph.node_positions.double().numpy()
    n_nodes = g.shape[0]
    faces = rest.faces.numpy()
    rest_v = rest.verts.numpy().astype(np.float64)

    class FreeNodes(torch.nn.Module):
        """Per-node transforms of one frame as free parameters (stands in for Ψ)."""

        def __init__(self, tf: NodeTransforms | None = None) -> None:
            super().__init__()
            self.dq = torch.nn.Parameter(torch.zeros(n_nodes, 4))
            self.t = torch.nn.Parameter(torch.zeros(n_nodes, 3))
            if tf is not None:
                with torch.no_grad():
                    self.dq.copy_(tf.quat_wxyz.float())
                    self.dq[:, 0] -= 1.0
                    self.t.copy_(tf.t.float())

        def forward(self, p, taus):  # noqa: ARG002 - the network's signature
            n_t = taus.shape[0]
            ident = torch.zeros(n_nodes, 4)
            ident[:, 0] = 1.0
            q = quat_normalize(ident + self.dq)
            return NodeTransforms(
                q.expand(n_t, n_nodes, 4),
                torch.eye(3).expand(n_t, n_nodes, 3, 3),
                self.t.expand(n_t, n_nodes, 3),
                torch.ones(n_t, n_nodes),
            )

    def truth_transforms(tau: float) -> NodeTransforms:
        gs = wm.to_source(g)
        R, t = scene.transform_at(torch.from_numpy(gs).float(), tau)
        R, t = R.double().numpy(), t.double().numpy()
        M = wm.rotation
        R_p = np.einsum("ij,pjk,lk->pil", M, R, M)  # x_p' = M R M^T (x_p - b) + ...
        moved = wm.to_pipeline(np.einsum("pij,pj->pi", R, gs) + t)
        t_world = moved - np.einsum("pij,pj->pi", R_p, g)
        return NodeTransforms.from_world_rigid(
            torch.from_numpy(R_p), torch.from_numpy(t_world), torch.from_numpy(g)
        )

    def score(net: torch.nn.Module, frame: int) -> dict:
        idx = np.array([frame])
        with torch.no_grad():
            loss, terms, _ = objective(net, idx)
            sk, dg = rest.deform(net, objective.times[idx])
            out = render(rest.frame_gaussians(dg, 0), objective.camera, dyn.WHITE)
            v = sk.verts[0].numpy().astype(np.float64)
        src = int(pre.record.frame_indices[frame])
        return {
            "loss": float(loss),
            **{k: float(v) for k, v in terms.items() if k in MAIN_TERMS},
            "other_terms": {k: float(v) for k, v in terms.items() if k not in MAIN_TERMS},
            "psnr": float(psnr(out.rgb, objective.target_rgb[frame])),
            "chamfer": chamfer(wm.to_source(v), faces, truth.verts[src], truth.faces),
            "top_turn_deg": _top_turn_deg(rest_v, v),
        }

    def fit(net: torch.nn.Module, frame: int) -> torch.nn.Module:
        opt = torch.optim.Adam(net.parameters(), lr=args.lr)
        idx = np.array([frame])
        for _ in range(args.steps):
            opt.zero_grad(set_to_none=True)
            loss, _, _ = objective(net, idx)
            loss.backward()
            opt.step()
        return net

    rows = []
    print(
        f"{'frame':>5} {'start':>11} {'loss':>8} {'ref':>9} {'mask':>9} {'arap':>8} "
        f"{'track':>9} {'PSNR':>6} {'Chamfer':>8} {'top turn':>8}"
    )
    for frame in [int(f) for f in args.frames.split(",") if f.strip()]:
        tau = float(objective.times[frame])
        src = int(pre.record.frame_indices[frame])
        true_turn = _top_turn_deg(truth.verts[0], truth.verts[src])
        t0 = time.perf_counter()
        cases = {
            "rest": FreeNodes(),
            "truth": FreeNodes(truth_transforms(tau)),
            "free/rest": fit(FreeNodes(), frame),
            "free/truth": fit(FreeNodes(truth_transforms(tau)), frame),
        }
        for name, net in cases.items():
            row = {"frame": frame, "tau": tau, "start": name, "true_top_turn_deg": true_turn}
            row.update(score(net, frame))
            rows.append(row)
            print(
                f"{frame:>5} {name:>11} {row['loss']:8.3f} {row['ref']:9.6f} "
                f"{row['mask']:9.6f} {row.get('arap', 0.0):8.5f} {row.get('track', 0.0):9.2e} "
                f"{row['psnr']:6.2f} "
                f"{row['chamfer']:8.4f} {row['top_turn_deg']:8.1f}",
                flush=True,
            )
            if row["other_terms"]:
                rest_terms = "  ".join(f"{k} {v:.3g}" for k, v in row["other_terms"].items())
                print(f"{'':>17} unweighted: {rest_terms}")
        print(f"      (true top turn {true_turn:.1f} deg; {time.perf_counter() - t0:.0f} s)")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
