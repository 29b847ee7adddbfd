"""Two probes of what could lift the non-rigid mode without a better matcher (why neither is in the service).

    python bench/nonrigid_probes.py     # -> bench/results/nonrigid-probes.json

On TRAINING-range pairs (sequences 90,000.., as bench/nonrigid_tuning.py), served model, S = 1:

1. Non-rigid ICP after the matcher (the N-ICP that Lepard and the official 4DMatch flow evaluation run after
   matching): a deformation graph (nodes on a voxel grid of the source, one rigid motion each, fitted to the
   service's flow), then rounds of "warp by blending node motions -> nearest target point within a shrinking
   gate (point-to-plane projected) -> each node's motion refitted by weighted Kabsch". Reported: the flow's share
   of metric points within 4 / 8 cm (``acc4`` / ``acc8``) before and after, and IR / NFMR of the dense
   correspondences it yields (sample points within 2 cm of the target after the warp).
2. Seeds: NFMR of seed 0 against the best of K seeds (an oracle) and against picking the seed whose flow puts
   the most source points within 2 cm of the target (no ground truth).
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import run_meta, write_results  # noqa: E402
from bench.nonrigid import correspondence_metrics, metric_index, test_pairs  # noqa: E402
from bench.nonrigid_tuning import TUNING_SEEDS  # noqa: E402
from models.data.deforming import MATCH_SPLITS, DeformPair  # noqa: E402
from service.pipeline.nonrigid import NonRigidPipeline  # noqa: E402
from service.pipeline.pose import batched_kabsch  # noqa: E402
from service.pipeline.preprocess import pca_frames  # noqa: E402
from service.settings import DEFAULT_NONRIGID_MODEL_DIR  # noqa: E402

F64 = NDArray[np.float64]
NICP_DEFAULTS: dict[str, Any] = {"sample_voxel": 0.02, "node_spacing": 0.06, "node_neighbours": 48,
                                 "gates": [0.10, 0.08, 0.06, 0.05, 0.04, 0.03, 0.03, 0.02], "hold_weight": 0.2,
                                 "plane": 0.7, "blend_k": 4, "normal_k": 12, "match_distance": 0.02}
# the variants measured: the graph fitted to the flow alone (no ICP round), long and short gate schedules,
# point-to-point, finer nodes
VARIANTS: dict[str, dict[str, Any]] = {
    "graph_only": {"gates": []},
    "nicp_gates_10cm": {},
    "nicp_gates_10cm_point": {"plane": 0.0},
    "nicp_gates_3cm": {"gates": [0.03, 0.03, 0.02, 0.02]},
    "nicp_gates_3cm_nodes_4cm": {"gates": [0.03, 0.03, 0.02, 0.02], "node_spacing": 0.04, "node_neighbours": 24},
}


@dataclass
class DeformationGraph:
    nodes: F64          # (m, 3) node positions (source frame)
    rot: F64            # (m, 3, 3) each node's rotation
    trans: F64          # (m, 3) each node's translation: node motion x -> R x + t

    def warp(self, points: F64, k: int) -> F64:
        """points (n, 3) -> their positions under the blended node motions (inverse-distance, k nearest nodes)."""
        k = min(k, len(self.nodes))
        d, idx = cKDTree(self.nodes).query(points, k=k)
        d, idx = d.reshape(len(points), k), idx.reshape(len(points), k)
        w = 1.0 / (d + 1e-3)
        w /= w.sum(1, keepdims=True)
        moved = np.einsum("nkij,nj->nki", self.rot[idx], points) + self.trans[idx]      # (n, k, 3)
        return np.einsum("nk,nkd->nd", w, moved)


def voxel_pick(points: F64, voxel: float) -> NDArray[np.int64]:
    """Index of one point per occupied voxel (the first), sorted."""
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first)


def nonrigid_icp(x: F64, y0: F64, ref: F64, ref_tree: cKDTree, cfg: dict | None = None) -> tuple[DeformationGraph, F64]:
    """x (n, 3) source sample points, y0 (n, 3) their initial positions in the target, ref (m, 3) target points
    -> (the fitted graph, x's final positions)."""
    c = {**NICP_DEFAULTS, **(cfg or {})}
    node_idx = voxel_pick(x, float(c["node_spacing"]))
    nodes = x[node_idx]
    k = min(int(c["node_neighbours"]), len(x))
    dn, nb = cKDTree(x).query(nodes, k=k)                                # (m, k) each node's sample points
    sigma = float(c["node_spacing"])
    prior = np.exp(-dn ** 2 / (2 * sigma ** 2))
    xn = x[nb]
    rot, trans = batched_kabsch(xn, y0[nb], prior)                        # graph fitted to the initial flow
    graph = DeformationGraph(nodes, rot, trans)
    nk = min(int(c["normal_k"]), len(ref))
    normals = None
    if float(c["plane"]) > 0 and nk >= 3:
        _, rn = ref_tree.query(ref, k=nk)
        normals = pca_frames(ref[rn])[0]
    hold, plane = float(c["hold_weight"]), float(c["plane"])
    for gate in c["gates"]:
        w_cur = graph.warp(x, int(c["blend_k"]))
        d, j = ref_tree.query(w_cur, k=1, distance_upper_bound=float(gate))
        ok = np.isfinite(d)
        tgt = w_cur.copy()
        jj = j[ok]
        z = ref[jj]
        if normals is not None:
            nrm = normals[jj]
            proj = w_cur[ok] - np.einsum("nd,nd->n", w_cur[ok] - z, nrm)[:, None] * nrm
            z = plane * proj + (1 - plane) * z
        tgt[ok] = z
        wt = np.where(ok, 1.0, hold)
        rot, trans = batched_kabsch(xn, tgt[nb], prior * wt[nb])
        graph = DeformationGraph(nodes, rot, trans)
    return graph, graph.warp(x, int(c["blend_k"]))


def flow_accuracy(p: DeformPair, flow: F64) -> dict[str, float]:
    mi = metric_index(p)
    e = np.linalg.norm(p.src[mi] + flow[mi] - p.src_warped[mi], axis=1)
    return {"acc4": float(np.mean(e < 0.04)), "acc8": float(np.mean(e < 0.08))}


def nicp_probe(p: DeformPair, flow: F64, cfg: dict[str, Any]) -> dict[str, float]:
    """The service's dense flow -> N-ICP -> flow accuracy and the dense correspondences' IR / NFMR."""
    c = {**NICP_DEFAULTS, **cfg}
    si = voxel_pick(p.src, float(c["sample_voxel"]))
    x = p.src[si]
    tree = cKDTree(p.ref)
    graph, y = nonrigid_icp(x, x + flow[si], p.ref, tree, c)
    new_flow = graph.warp(p.src, int(c["blend_k"])) - p.src
    d, j = tree.query(y, distance_upper_bound=float(c["match_distance"]))
    ok = np.isfinite(d)
    m = correspondence_metrics(p, np.stack([si[ok], j[ok]], 1), new_flow)
    return {"ir": m["ir"], "nfmr": m["nfmr"], "num_correspondences": m["num_correspondences"],
            **flow_accuracy(p, new_flow)}


def mean_rows(rows: list[dict[str, float]]) -> dict[str, float]:
    return {k: round(float(np.mean([r[k] for r in rows])), 4) for k in rows[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_NONRIGID_MODEL_DIR)
    ap.add_argument("--pairs-per-split", type=int, default=20)
    ap.add_argument("--seeds", type=int, default=6, help="K of the seed probe")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "nonrigid-probes.json")
    args = ap.parse_args()
    pipe = NonRigidPipeline.load(args.model_dir, threads=args.threads)
    out: dict[str, Any] = {"nicp": {}, "seeds": {}}
    for split, (lo, hi) in MATCH_SPLITS.items():
        pairs = test_pairs(lo, hi, args.pairs_per_split, TUNING_SEEDS)
        base, variants = [], {v: [] for v in VARIANTS}
        nfmr = np.zeros((len(pairs), args.seeds))
        fit = np.zeros_like(nfmr)
        for k, p in enumerate(pairs):
            for seed in range(args.seeds):
                r = pipe.register(p.src, p.ref, num_steps=1, seed=seed)
                flow = r.flow.astype(np.float64)
                m = correspondence_metrics(p, r.correspondences[:, :2].astype(int), flow)
                nfmr[k, seed] = m["nfmr"]
                d, _ = cKDTree(p.ref).query(p.src + flow, distance_upper_bound=0.02)
                fit[k, seed] = np.mean(np.isfinite(d))
                if seed == 0:
                    base.append({"ir": m["ir"], "nfmr": m["nfmr"], "num_correspondences": m["num_correspondences"],
                                 **flow_accuracy(p, flow)})
                    for v, cfg in VARIANTS.items():
                        variants[v].append(nicp_probe(p, flow, cfg))
            print(f"[{split} {k + 1}/{len(pairs)}] {p.kind} served acc4 {base[-1]['acc4']:.2f} -> "
                  + " ".join(f"{v} {variants[v][-1]['acc4']:.2f}" for v in VARIANTS), flush=True)
        out["nicp"][split] = {"served": mean_rows(base), **{v: mean_rows(rows) for v, rows in variants.items()}}
        rows = np.arange(len(pairs))
        out["seeds"][split] = {"seed0_nfmr": round(float(nfmr[:, 0].mean()), 4),
                               "oracle_best_of_k_nfmr": round(float(nfmr.max(1).mean()), 4),
                               "picked_by_fitness_nfmr": round(float(nfmr[rows, fit.argmax(1)].mean()), 4)}
        print(split, out["nicp"][split], out["seeds"][split], flush=True)
    out["meta"] = run_meta(pipe.manifest, pairs_per_split=args.pairs_per_split, seeds=args.seeds, pair_seeds="90000..",
                           variants={v: {**NICP_DEFAULTS, **c} for v, c in VARIANTS.items()})
    write_results(out, args.out)


if __name__ == "__main__":
    main()
