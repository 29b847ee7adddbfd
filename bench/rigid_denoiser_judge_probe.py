"""Probe: the denoiser g_theta as a judge of poses ("does the model confirm the matches this pose implies?").

    python bench/rigid_denoiser_judge_probe.py     # -> bench/results/rigid_denoiser_judge_probe.json

bench/rigid_candidates_probe.py found the truth among box-turn candidates far more often than the calibrated
confidence picks it (README, Status). That confidence is a logistic over hand-made features. Diff-Reg's own
model is a judge of matching matrices: given a noisy E_t it predicts E_0. So for a pose T build the matrix T
implies, E_0(T) = 1 at the mutual-NN superpoint pairs under T within the training match radius (as training's
E_0 is built from the true pose), noise it to timestep t as training does (x_t = sqrt(ab_t) E_0(T) +
sqrt(1 - ab_t) f_eps, one fixed noise draw, seed 7), run ONE denoiser call, and read

    mass_t(T) = mean of x0_pred over the entries of E_0(T)   (does g_theta keep the matches T implies?)

A pose the features support should keep its mass; a wrong pose's matches should be dropped. Per pair (the
same pairs and candidates as bench/rigid_candidates_probe.py: the served answer T0, every box-turn candidate,
the TOP refined by ICP, and the ground truth for reference):

* AUROC, right vs wrong, over the served answer and the refined candidates of every pair, for mass_t
  (t = 300, 500, 700), the calibrated confidence (same features for all poses) and fitness;
* recall when the pose of highest score among {T0, refined} is taken ("pick_*"), against the served recall
  and the oracle over that set;
* the shortlist question: the refined set is the TOP candidates by coarse fitness; "shortlist_oracle_*" is
  the oracle when the TOP are chosen by coarse fitness (as served by the probe) or by mass_500 of the
  unrefined candidates instead;
* "gt_mass_beats_wrong_served": of the pairs whose served answer is wrong, how often the truth gets more
  mass than it (whether the judge could prefer the truth at all).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import run_meta, write_results  # noqa: E402
from bench.rigid_candidates_probe import TOP, Judge, calibrated_pipeline, candidates, probe_splits  # noqa: E402
from bench.rigid_symmetry_probe import ok  # noqa: E402
from service.pipeline import RegistrationPipeline  # noqa: E402
from service.pipeline.ddim import rigid_noise  # noqa: E402
from service.pipeline.pose import fitness_rmse  # noqa: E402
from service.pipeline.preprocess import mutual_nn_matches  # noqa: E402
from service.pipeline.trust import auroc  # noqa: E402
from service.settings import DEFAULT_MODEL_DIR  # noqa: E402

TIMESTEPS = (300, 500, 700)
NOISE_SEED = 7


def implied_matrix(t: np.ndarray, sp_s: np.ndarray, sp_r: np.ndarray, radius: float) -> np.ndarray:
    """E_0(T): (N, M) float32, 1 at the mutual-NN superpoint pairs under pose T closer than ``radius``."""
    x0 = np.zeros((len(sp_s), len(sp_r)), np.float32)
    m = mutual_nn_matches(sp_s @ t[:3, :3].T + t[:3, 3], sp_r, radius)
    x0[m[:, 0], m[:, 1]] = 1.0
    return x0


def kept_mass(x0: np.ndarray, x0_pred: np.ndarray) -> float:
    """Mean prediction over E_0's entries (0 for a pose that implies no match)."""
    on = x0 > 0.5
    return float(x0_pred[on].mean()) if on.any() else 0.0


class MassJudge:
    """mass_t(T) for one pair: the denoiser called once on E_0(T) noised to t (fixed noise)."""

    def __init__(self, pipe: RegistrationPipeline, judge: Judge) -> None:
        self.pipe, self.j = pipe, judge
        cfg = pipe.config
        self.radius = float(cfg["preprocess"]["match_radius"])
        self.alpha_bar = np.asarray(pipe.manifest.data["schedule"]["alpha_bar"], np.float64)
        shape = (len(judge.sp_s), len(judge.sp_r))
        self.noise = rigid_noise(np.random.default_rng(NOISE_SEED), shape, float(cfg["matching"]["noise_scale"]))
        self.t_dtype = pipe.denoiser.dtype("t")

    def mass(self, t_pose: np.ndarray, t: int) -> float:
        x0 = implied_matrix(t_pose, self.j.sp_s, self.j.sp_r, self.radius)
        ab = self.alpha_bar[t]
        x_t = (np.sqrt(ab) * x0 + np.sqrt(1.0 - ab) * self.noise).astype(np.float32)
        out = self.pipe.denoiser.run(x_t=x_t, t=np.array([t], dtype=self.t_dtype), **self.j.feats)
        return kept_mass(x0, out["x0_pred"])


def probe(pipe: RegistrationPipeline, p: dict[str, Any]) -> dict[str, Any]:
    c = candidates(pipe, p)
    j, gt = c["judge"], c["gt"]
    mj = MassJudge(pipe, j)
    poses = [c["served"]] + c["refined"]                      # index 0: the served answer
    row: dict[str, Any] = {"ok": [ok(t, gt) for t in poses],
                           "conf": [round(j.confidence(t), 4) for t in poses],
                           "fitness": [round(fitness_rmse(j.score, j.ref_tree, t, 2.0 * j.vs)[0], 4) for t in poses]}
    for t in TIMESTEPS:
        row[f"mass{t}"] = [round(mj.mass(pose, t), 4) for pose in poses]
        row[f"gt_mass{t}"] = round(mj.mass(gt, t), 4)
    by_fit = np.argsort(c["coarse_fit"])[::-1][:TOP]
    raw_mass = [mj.mass(t, 500) for t in c["candidates"]]
    by_mass = np.argsort(raw_mass)[::-1][:TOP]
    refined_ok = {int(i): x for i, x in zip(by_fit, row["ok"][1:])}      # refine only what the fitness list lacks
    row["shortlist_oracle_fit"] = row["ok"][0] or any(refined_ok.values())
    row["shortlist_oracle_mass"] = row["ok"][0] or any(
        refined_ok[int(i)] if int(i) in refined_ok else ok(j.refine(c["candidates"][i]), gt) for i in by_mass)
    row["candidates"] = len(c["candidates"])
    return row


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    keys = ["conf", "fitness"] + [f"mass{t}" for t in TIMESTEPS]
    labels = [x for r in rows for x in r["ok"]]
    s: dict[str, Any] = {"pairs": len(rows), "poses": len(labels), "right_poses": int(sum(labels)),
                         "served": round(float(np.mean([r["ok"][0] for r in rows])), 4),
                         "oracle": round(float(np.mean([any(r["ok"]) for r in rows])), 4)}
    s["auroc"] = {k: round(auroc([x for r in rows for x in r[k]], labels), 4) for k in keys}
    s["pick"] = {k: round(float(np.mean([r["ok"][int(np.argmax(r[k]))] for r in rows])), 4) for k in keys}
    for k in ("shortlist_oracle_fit", "shortlist_oracle_mass"):
        s[k] = round(float(np.mean([r[k] for r in rows])), 4)
    wrong = [r for r in rows if not r["ok"][0]]
    s["gt_mass_beats_wrong_served"] = {str(t): round(float(np.mean([r[f"gt_mass{t}"] > r[f"mass{t}"][0]
                                                                     for r in wrong])), 4) if wrong else None
                                       for t in TIMESTEPS}
    return s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR)
    ap.add_argument("--pairs-per-split", type=int, default=60)
    ap.add_argument("--held-out", action="store_true", help="bench/rigid.py's held-out pairs instead")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "rigid_denoiser_judge_probe.json")
    args = ap.parse_args()
    pipe = calibrated_pipeline(args.model_dir, args.threads, "this probe compares with its confidence")
    out: dict[str, Any] = {"splits": {}, "per_pair": {}}
    for name, pairs in probe_splits(args.held_out, args.pairs_per_split).items():
        rows = []
        for k, p in enumerate(pairs):
            rows.append(probe(pipe, p))
            r = rows[-1]
            print(f"[{name} {k + 1}/{len(pairs)}] ok {r['ok']} mass500 {r['mass500']} conf {r['conf']}", flush=True)
        out["per_pair"][name] = rows
        out["splits"][name] = summarise(rows)
        print(name, out["splits"][name], flush=True)
    out["meta"] = run_meta(pipe.manifest, top=TOP, timesteps=list(TIMESTEPS), noise_seed=NOISE_SEED,
                           held_out=args.held_out)
    write_results(out, args.out)


if __name__ == "__main__":
    main()
