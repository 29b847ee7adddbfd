"""Probe: pose candidates beyond the chains, picked by the calibrated confidence instead of fitness.

    python bench/rigid_candidates_probe.py     # -> bench/results/rigid_candidates_probe.json

bench/rigid_symmetry_probe.py found that the 23 box turns of the answer would reach the truth on more pairs
(an oracle), but that fitness picks wrong turned poses (in box rooms they cover more than the truth). The
calibrated confidence separates right from wrong answers far better than fitness (README, Trust), so this
probe asks whether it can pick among such candidates. On the TRAINING-range pairs of bench/compare_models.py
(60 per split, rng 11), per pair:

* the served answer T0 (K = 3 chains, escalation, the calibration's ranking);
* the backbone's one-shot matches (service.pipeline.one_shot_plan, union of row / column maxima): the
  correspondences every candidate is judged with, so the answer and the candidates get the same features;
* candidates: for each of the 24 rotations D of the cube group in the target's Manhattan frame Q (identity
  included), R = Q D Q^T R0, with the translation most one-shot matches vote for and the one most of the
  answer's own correspondences vote for (0.15 m); the 6 best by coarse fitness refined by point-to-plane ICP;
* each candidate's trust features (service.pipeline.trust.trust_features: its inliers among the one-shot
  matches, 0.1 m; the descriptor agreement; fitness; free space; support set to the answer's) and calibrated
  confidence; the same for T0.

Reported per split: recall of the served answers; an oracle (any candidate right); "best_conf": the candidate
of highest confidence replaces T0 when it beats T0's confidence (same features) by more than --margin (and
the same for larger margins, "best_conf_by_margin"); and "best_fit" as in the symmetry probe.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import run_meta, write_results  # noqa: E402
from bench.compare_models import SPLITS, train_range_pairs  # noqa: E402
from bench.nonrigid_probes import voxel_pick  # noqa: E402
from bench.rigid import REAL, real_pairs, synthetic_pairs  # noqa: E402
from bench.rigid_symmetry_probe import CUBE, VOTE_RADIUS, manhattan_frame, ok  # noqa: E402
from service.pipeline import (ONE_SHOT_TEMPERATURE, SCORE_POINTS, RegistrationPipeline, backbone_feed,  # noqa: E402
                              one_shot_plan)
from service.pipeline.pose import extract_correspondences, fitness_rmse, icp_point_to_plane, make_transform  # noqa: E402
from service.pipeline.trust import Descriptors, trust_features  # noqa: E402
from service.settings import DEFAULT_MODEL_DIR  # noqa: E402

TOP, INLIER = 6, 0.1
MARGINS = (0.0, 0.05, 0.1, 0.2, 0.3)


def margin_recall(rows: list[dict[str, Any]], margin: float) -> float:
    """Recall when the best-confidence candidate replaces the answer only if it gains more than ``margin``
    (from rows probed with a smaller margin: a row replaced there is replaced here iff its gain is larger)."""
    return round(float(np.mean([r["best_conf"] if r["conf_best"] > r["conf_served"] + margin else r["served"]
                                for r in rows])), 4)


def vote(r: np.ndarray, s_pts: np.ndarray, r_pts: np.ndarray) -> np.ndarray | None:
    """The translation most pairs (s, r) agree on under rotation r (1-point voting, VOTE_RADIUS)."""
    if len(s_pts) == 0:
        return None
    t = r_pts - s_pts @ r.T
    votes = np.array([len(x) for x in cKDTree(t).query_ball_point(t, VOTE_RADIUS)])
    near = np.linalg.norm(t - t[votes.argmax()], axis=1) < VOTE_RADIUS
    return t[near].mean(0)


class Judge:
    """One pair in the service's re-centred frames: the fine clouds, trees, superpoints, one-shot matches and
    descriptors; ``confidence(T)`` = the calibration's confidence of pose T with the one-shot matches."""

    def __init__(self, pipe: RegistrationPipeline, src: np.ndarray, ref: np.ndarray, served: Any) -> None:
        self.pipe, self.c_src, self.c_ref = pipe, src.mean(0), ref.mean(0)
        s_in, r_in = pipe._prepare(src - self.c_src, None, "source"), pipe._prepare(ref - self.c_ref, None, "target")
        bb = pipe.backbone.run(**backbone_feed(s_in, r_in))
        self.feats = {"src_feats": bb["src_feats"], "ref_feats": bb["ref_feats"],    # the denoiser's inputs
                      "src_points_c": s_in.points_c, "ref_points_c": r_in.points_c}
        self.src_f, self.ref_f = s_in.points_f.astype(np.float64), r_in.points_f.astype(np.float64)
        self.src_tree, self.ref_tree = cKDTree(self.src_f), cKDTree(self.ref_f)
        self.score = self.src_f[::max(1, len(self.src_f) // SCORE_POINTS)]
        self.coarse = self.src_f[voxel_pick(self.src_f, 0.05)]
        self.sp_s, self.sp_r = s_in.points_c.astype(np.float64), r_in.points_c.astype(np.float64)
        self.desc = Descriptors.of(bb["src_feats"], bb["ref_feats"], self.sp_r,
                                   pipe.config["preprocess"]["coarse_voxel"])
        self.corr = extract_correspondences(one_shot_plan(bb["src_feats"], bb["ref_feats"], ONE_SHOT_TEMPERATURE), 0.0)
        self.vs = float(served.voxel_size)
        self.support = float(served.trust_features["support"]) if served.trust_features else 1.0

    def centred(self, t: np.ndarray) -> np.ndarray:
        e = np.eye(3)
        return make_transform(e, -self.c_ref) @ t @ make_transform(e, self.c_src)

    def confidence(self, t: np.ndarray) -> float:
        i, j = self.corr[:, 0].astype(int), self.corr[:, 1].astype(int)
        mask = np.linalg.norm(self.sp_s[i] @ t[:3, :3].T + t[:3, 3] - self.sp_r[j], axis=1) < INLIER
        fit = fitness_rmse(self.score, self.ref_tree, t, 2.0 * self.vs)[0]
        f = trust_features(t, self.src_f, self.ref_f, self.src_tree, self.ref_tree, self.vs, fit, self.score,
                           self.corr, mask, self.sp_s, 1, 1, self.desc)
        f["support"] = self.support
        assert self.pipe.calibration is not None
        return self.pipe.calibration.confidence(f)

    def refine(self, t: np.ndarray) -> np.ndarray:
        t = icp_point_to_plane(self.coarse, self.ref_tree, self.ref_f, t, 0.15, 10)
        return icp_point_to_plane(self.coarse, self.ref_tree, self.ref_f, t, 0.05, 20)


def candidates(pipe: RegistrationPipeline, p: dict[str, Any]) -> dict[str, Any]:
    """One pair: the served answer, its judge, and the box-turn candidates (all, and the TOP refined by ICP),
    every pose in the judge's re-centred frames."""
    r = pipe.register(p["src"], p["ref"], seed=0)
    j = Judge(pipe, p["src"], p["ref"], r)
    t0, gt = j.centred(r.transformation), j.centred(p["gt"])
    q = manhattan_frame(j.ref_f)
    own = r.correspondences[:, :2].astype(int)                   # the answer's correspondences (uploaded indices)
    own_s, own_r = p["src"][own[:, 0]] - j.c_src, p["ref"][own[:, 1]] - j.c_ref
    os_s, os_r = j.sp_s[j.corr[:, 0].astype(int)], j.sp_r[j.corr[:, 1].astype(int)]
    cands = []
    for d in CUBE:
        rot = q @ d @ q.T @ t0[:3, :3]
        for s_pts, r_pts in ((os_s, os_r), (own_s, own_r)):
            t = vote(rot, s_pts, r_pts)
            if t is not None:
                cands.append(make_transform(rot, t))
    coarse_fit = [fitness_rmse(j.coarse, j.ref_tree, t, 0.1)[0] for t in cands]
    refined = [j.refine(cands[i]) for i in np.argsort(coarse_fit)[::-1][:TOP]]
    return {"result": r, "judge": j, "served": t0, "gt": gt, "candidates": cands, "coarse_fit": coarse_fit,
            "refined": refined}


def probe(pipe: RegistrationPipeline, p: dict[str, Any], margin: float) -> dict[str, Any]:
    c = candidates(pipe, p)
    j, t0, gt, refined = c["judge"], c["served"], c["gt"], c["refined"]
    confs = [j.confidence(t) for t in refined]
    fits = [fitness_rmse(j.score, j.ref_tree, t, 2.0 * j.vs)[0] for t in refined]
    c0, f0 = j.confidence(t0), fitness_rmse(j.score, j.ref_tree, t0, 2.0 * j.vs)[0]
    served = ok(t0, gt)
    bc, bf = int(np.argmax(confs)), int(np.argmax(fits))
    return {"served": served, "oracle": served or any(ok(t, gt) for t in c["candidates"] + refined),
            "best_conf": ok(refined[bc], gt) if confs[bc] > c0 + margin else served,
            "best_fit": ok(refined[bf], gt) if fits[bf] > f0 else served,
            "status": c["result"].status, "conf_served": round(c0, 4), "conf_best": round(confs[bc], 4)}


def probe_splits(held_out: bool, per_split: int) -> dict[str, list[dict[str, Any]]]:
    """The training-range pairs of bench/compare_models.py (rng 11), or with ``held_out`` bench/rigid.py's pairs
    (its order of draws from its generator, so the same pairs as `bench/rigid.py --real-motions 6`)."""
    if held_out:
        rng = np.random.default_rng(2026)
        splits = {}
        if (REAL / "pairs.json").exists():
            splits["real_3dmatch"] = real_pairs(rng, motions=0)
            splits["real_3dmatch_moved"] = real_pairs(rng, motions=6)
        splits["synthetic_overlap_10_30"] = synthetic_pairs(per_split, 0.1, 0.3, rng)
        splits["synthetic_overlap_30_100"] = synthetic_pairs(per_split, 0.3, 1.01, rng)
        return splits
    rng = np.random.default_rng(11)
    return {name: train_range_pairs(per_split, lo, hi, first, rng) for name, (lo, hi, first) in SPLITS.items()}


def calibrated_pipeline(model_dir: Path, threads: int, why: str) -> RegistrationPipeline:
    """The rigid pipeline of ``model_dir``; exits when it has no calibration (the probes judge by it)."""
    pipe = RegistrationPipeline.load(model_dir, threads=threads)
    if pipe.calibration is None:
        raise SystemExit(f"{model_dir}: no calibration.json; {why}")
    return pipe


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR)
    ap.add_argument("--pairs-per-split", type=int, default=60)
    ap.add_argument("--margin", type=float, default=0.0, help="confidence a candidate must gain over the answer")
    ap.add_argument("--held-out", action="store_true", help="bench/rigid.py's held-out pairs instead (its splits, "
                    "same pairs as `bench/rigid.py --real-motions 6`): a check of the margin chosen on training range")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "rigid_candidates_probe.json")
    args = ap.parse_args()
    pipe = calibrated_pipeline(args.model_dir, args.threads, "this probe picks by its confidence")
    splits = probe_splits(args.held_out, args.pairs_per_split)
    out: dict[str, Any] = {"splits": {}, "per_pair": {}}
    for name, pairs in splits.items():
        rows = []
        for k, p in enumerate(pairs):
            rows.append(probe(pipe, p, args.margin))
            print(f"[{name} {k + 1}] {rows[-1]}", flush=True)
        out["per_pair"][name] = rows
        out["splits"][name] = {k: round(float(np.mean([r[k] for r in rows])), 4)
                               for k in ("served", "oracle", "best_conf", "best_fit")}
        out["splits"][name]["pairs"] = len(rows)
        out["splits"][name]["best_conf_by_margin"] = {str(m): margin_recall(rows, m) for m in MARGINS if m >= args.margin}
        print(name, out["splits"][name], flush=True)
    out["meta"] = run_meta(pipe.manifest, top=TOP, vote_radius_m=VOTE_RADIUS, inlier_m=INLIER, margin=args.margin)
    write_results(out, args.out)


if __name__ == "__main__":
    main()
