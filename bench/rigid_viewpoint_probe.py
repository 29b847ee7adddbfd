"""Probe: would the scanners' positions let us judge poses? A free-space check from each sensor's viewpoint.

    python bench/rigid_viewpoint_probe.py     # -> bench/results/rigid_viewpoint_probe.json

Most failures at 10-30 % overlap are floor-on-floor or wall-on-wall poses that lay more of the source on the
target than the truth does (README, Rigid status), so no check of the fit alone can prefer the truth. A scan
knows more than its points: where its sensor was. 3DMatch fragments and ours are in their first camera's
frame (the sensor at the origin; a PCD file's VIEWPOINT says the same). From the target's sensor, every
target point says "the ray up to here was empty"; a pose that puts source surfaces in front of what the
target sensor measured, along its rays, contradicts the target's own scan (and the same from the source's
sensor). The truth should violate almost nothing; floor-on-floor poses push walls and furniture through the
other room.

Per pair (the TRAINING-range pairs of bench/compare_models.py, rng 11, as the other rigid probes), poses in the
judge's re-centred frames (bench/rigid_candidates_probe.Judge): the served answer, the truth, the chains'
hypotheses refined by ICP, and the box-turn candidates of bench/rigid_candidates_probe (the TOP refined there
and the next 10 by coarse fitness, refined). Each pose's violation = the worse direction's share of its moved
points (2.5 cm grid, every second point) that fall in a ray bin of the other cloud's spherical range image
(--res degrees) and lie nearer its sensor than the range measured there by more than --tol m + 3 %.

Rule: keep the answer when its violation is at most tau; otherwise, of all poses at most tau, the one of best
calibrated confidence (or, ``by_fit``, best fitness); none: the answer. Reported per tau, with the served recall
and the oracle over those poses (the ceiling of any judge of them). ``real_truth``: the truth's violation on the
real 3DMatch pairs as given (the sensor at each fragment's origin), when ../shared/data/real is there.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import run_meta, write_results  # noqa: E402
from bench.nonrigid_probes import voxel_pick  # noqa: E402
from bench.rigid_candidates_probe import TOP, calibrated_pipeline, candidates, probe_splits  # noqa: E402
from bench.rigid import REAL, real_pairs  # noqa: E402
from bench.rigid_symmetry_probe import ok  # noqa: E402
from service.pipeline.pose import apply_transform, fitness_rmse, rigid_inverse  # noqa: E402
from service.settings import DEFAULT_MODEL_DIR  # noqa: E402

F64 = NDArray[np.float64]
REL = 0.03
TAUS = (0.02, 0.04, 0.06, 0.1)
MORE = 10                                   # box-turn candidates refined beyond the TOP ones


class RangeImage:
    """A cloud seen from its sensor: the nearest range in each (azimuth, elevation) bin of ``res`` degrees."""

    def __init__(self, points: F64, viewpoint: F64, res: float) -> None:
        self.viewpoint, self.res = np.asarray(viewpoint, np.float64), np.deg2rad(res)
        self.na, self.ne = int(np.ceil(2 * np.pi / self.res)), int(np.ceil(np.pi / self.res)) + 1
        idx, r = self.bins(points)
        self.near = np.full(self.na * self.ne, np.inf)
        np.minimum.at(self.near, idx, r)

    def bins(self, points: F64) -> tuple[NDArray[np.int64], F64]:
        v = np.asarray(points, np.float64) - self.viewpoint
        r = np.linalg.norm(v, axis=1) + 1e-12
        ia = ((np.arctan2(v[:, 1], v[:, 0]) + np.pi) / self.res).astype(np.int64) % self.na
        ie = np.clip(((np.arcsin(np.clip(v[:, 2] / r, -1, 1)) + np.pi / 2) / self.res).astype(np.int64), 0, self.ne - 1)
        return ie * self.na + ia, r

    def violation(self, points: F64, tol: float) -> float:
        """Share of ``points`` (in this cloud's frame) seen by a bin that lie in front of its range."""
        idx, r = self.bins(points)
        near = self.near[idx]
        seen = np.isfinite(near)
        return float((seen & (r < near * (1 - REL) - tol)).sum() / max(int(seen.sum()), 1))


def pose_violation(t: F64, src: F64, ref: F64, src_img: RangeImage, ref_img: RangeImage, tol: float) -> float:
    return max(ref_img.violation(apply_transform(t, src), tol), src_img.violation(apply_transform(rigid_inverse(t), ref), tol))


def collect(pipe: Any, p: dict[str, Any]) -> dict[str, Any]:
    """One pair's poses (answer, truth, refined hypotheses and box turns), their confidences, fitness, rightness."""
    c = candidates(pipe, p)
    j, gt = c["judge"], c["gt"]
    order = np.argsort(c["coarse_fit"])[::-1]
    poses = {"served": [c["served"]], "gt": [gt],
             "hyps": [j.refine(j.centred(h.transformation)) for h in c["result"].hypotheses],
             "turns": c["refined"] + [j.refine(c["candidates"][i]) for i in order[TOP:TOP + MORE]]}
    return {"poses": poses, "judge": j,
            "conf": {k: [j.confidence(t) for t in v] for k, v in poses.items()},
            "fit": {k: [fitness_rmse(j.score, j.ref_tree, t, 2.0 * j.vs)[0] for t in v] for k, v in poses.items()},
            "ok": {k: [ok(t, gt) for t in v] for k, v in poses.items()},
            "src_vp": p["src_viewpoint"] - j.c_src, "ref_vp": p["ref_viewpoint"] - j.c_ref}


def range_images(c: dict[str, Any], res: float) -> tuple[F64, F64, RangeImage, RangeImage]:
    """The judge's fine clouds (every second point) and their range images from each sensor, at ``res`` degrees."""
    j = c["judge"]
    src, ref = j.src_f[::2], j.ref_f[::2]
    return src, ref, RangeImage(src, c["src_vp"], res), RangeImage(ref, c["ref_vp"], res)


def violations(c: dict[str, Any], images: tuple[F64, F64, RangeImage, RangeImage], tol: float) -> dict[str, list[float]]:
    src, ref, s_img, r_img = images
    return {k: [pose_violation(t, src, ref, s_img, r_img, tol) for t in v] for k, v in c["poses"].items()}


def pick(c: dict[str, Any], v: dict[str, list[float]], tau: float, key: str) -> bool:
    if v["served"][0] <= tau:
        return c["ok"]["served"][0]
    good = [(c[key][g][i], c["ok"][g][i]) for g in ("served", "hyps", "turns") for i in range(len(v[g])) if v[g][i] <= tau]
    return max(good)[1] if good else c["ok"]["served"][0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR)
    ap.add_argument("--pairs-per-split", type=int, default=60)
    ap.add_argument("--res", type=float, nargs="+", default=[1.0, 2.0], help="ray bin sizes, degrees")
    ap.add_argument("--tol", type=float, nargs="+", default=[0.05, 0.1, 0.2], help="m in front of the range")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "rigid_viewpoint_probe.json")
    args = ap.parse_args()
    pipe = calibrated_pipeline(args.model_dir, args.threads, "this probe picks by its confidence")
    out: dict[str, Any] = {"splits": {}, "per_pair": {}}
    for name, pairs in probe_splits(False, args.pairs_per_split).items():
        rows, per = [], []
        for k, p in enumerate(pairs):
            c = collect(pipe, p)
            images = {res: range_images(c, res) for res in args.res}         # one per bin size, not per tolerance
            vs = {f"{res}:{tol}": violations(c, images[res], tol) for res in args.res for tol in args.tol}
            rows.append((c, vs))
            per.append({"served": c["ok"]["served"][0], "oracle": any(any(x) for g, x in c["ok"].items() if g != "gt"),
                        "violation": {k: {"served": round(v["served"][0], 4), "gt": round(v["gt"][0], 4)} for k, v in vs.items()}})
            print(f"[{name} {k + 1}/{len(pairs)}] {per[-1]}", flush=True)
        summary: dict[str, Any] = {"pairs": len(rows), "served": round(float(np.mean([r["served"] for r in per])), 4),
                                   "oracle": round(float(np.mean([r["oracle"] for r in per])), 4), "by_setting": {}}
        for setting in rows[0][1]:
            gt_v = np.array([v[setting]["gt"][0] for _, v in rows])
            right = np.array([v[setting]["served"][0] for c, v in rows if c["ok"]["served"][0]])
            wrong = np.array([v[setting]["served"][0] for c, v in rows if not c["ok"]["served"][0]])
            summary["by_setting"][setting] = {
                "truth_violation_p90": round(float(np.percentile(gt_v, 90)), 4),
                "right_answer_violation_p90": round(float(np.percentile(right, 90)), 4) if len(right) else None,
                "wrong_answer_violation_median": round(float(np.median(wrong)), 4) if len(wrong) else None,
                "recall_by_conf": {str(t): round(float(np.mean([pick(c, v[setting], t, "conf") for c, v in rows])), 4)
                                   for t in TAUS},
                "recall_by_fit": {str(t): round(float(np.mean([pick(c, v[setting], t, "fit") for c, v in rows])), 4)
                                  for t in TAUS}}
        out["splits"][name], out["per_pair"][name] = summary, per
        print(name, summary, flush=True)
    if (REAL / "pairs.json").exists():
        out["real_truth"] = {}
        for p in real_pairs(np.random.default_rng(0), motions=0):
            # one point per 2.5 cm voxel (the judge's fine grid), every second one, as for the synthetic pairs
            src, ref = (q[voxel_pick(q, 0.025)][::2] for q in (p["src"], p["ref"]))
            images = {res: (RangeImage(src, p["src_viewpoint"], res), RangeImage(ref, p["ref_viewpoint"], res))
                      for res in args.res}
            out["real_truth"][p["name"]] = {
                f"{res}:{tol}": round(pose_violation(p["gt"], src, ref, *images[res], tol), 4)
                for res in args.res for tol in args.tol}
        print("real_truth", out["real_truth"], flush=True)
    out["meta"] = run_meta(pipe.manifest, rel=REL, top=TOP, more=MORE, taus=list(TAUS))
    write_results(out, args.out)


if __name__ == "__main__":
    main()
