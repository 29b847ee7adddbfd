"""Why more DDIM steps do not help our rigid model: what g_theta sees at each step, at inference vs in training.

    python bench/steps_diagnosis.py            # -> bench/results/steps_diagnosis.json + .png

Same held-out pairs as bench/rigid.py (synthetic, split by overlap). For one S-step DDIM chain per pair
(default S = 20, the chain the service would run with num_steps=20), at every step t:

  * inference: the x_t the sampler really feeds g_theta. We record the pose g_theta reads off x_t (the
    denoiser graph's ``warp_src_to_ref`` output: weighted Procrustes on x_t's mutual maxima, the paper's warp)
    as its rotation / translation error against the ground truth, and the quality of g_theta's prediction
    x0_pred: the share of its mutual maxima that are true matches (superpoints within 0.1 m under GT).
  * training: x_t = sqrt(a_t) E_0 + sqrt(1 - a_t) n, what training shows g_theta at the same t (E_0 the
    ground-truth matching, n the rigid noise): the same two measures.

If the warp is right in training and wrong at inference, the later steps feed g_theta a pose it has learnt to
trust but that carries no information: that is the exposure bias that keeps S > 1 from helping. The training
side needs the ground truth, so it is a diagnosis, not something a request can do.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from rigid import errors, synthetic_pairs  # noqa: E402

from bench.common import machine, pyplot, write_results  # noqa: E402
from service.pipeline import RegistrationPipeline, backbone_feed  # noqa: E402
from service.pipeline.ddim import DdimSchedule, ddim_step, initial_noise, rigid_noise  # noqa: E402
from service.pipeline.pose import make_transform  # noqa: E402
from service.pipeline.preprocess import mutual_nn_matches  # noqa: E402
from service.settings import DEFAULT_MODEL_DIR  # noqa: E402

INLIER_M = 0.1


def mutual_inlier_ratio(x0: np.ndarray, src_gt: np.ndarray, ref: np.ndarray) -> float:
    """Share of the mutual maxima of the plan x0 (N, M) whose superpoints are within INLIER_M under GT."""
    r, c = x0.argmax(1), x0.argmax(0)
    mut = np.flatnonzero(c[r] == np.arange(len(r)))
    return float((np.linalg.norm(src_gt[mut] - ref[r[mut]], axis=1) < INLIER_M).mean()) if len(mut) else 0.0


def diagnose(pipe: RegistrationPipeline, p: dict[str, Any], schedule: DdimSchedule) -> dict[str, list[float]]:
    """One pair -> per step: warp errors and x0_pred inlier ratio, at inference and on training inputs."""
    cfg = pipe.config
    c_src, c_ref = p["src"].mean(0), p["ref"].mean(0)
    src = pipe._prepare(p["src"] - c_src, None, "source")
    ref = pipe._prepare(p["ref"] - c_ref, None, "target")
    bb = pipe.backbone.run(**backbone_feed(src, ref))
    feats = {"src_feats": bb["src_feats"], "ref_feats": bb["ref_feats"],
             "src_points_c": src.points_c, "ref_points_c": ref.points_c}
    gt = make_transform(np.eye(3), -c_ref) @ p["gt"] @ make_transform(np.eye(3), c_src)   # re-centred frames
    src_gt = src.points_c.astype(np.float64) @ gt[:3, :3].T + gt[:3, 3]
    ref_c = ref.points_c.astype(np.float64)
    shape = (len(src_gt), len(ref_c))
    e0 = np.zeros(shape, np.float32)
    m = mutual_nn_matches(src_gt, ref_c, float(cfg["preprocess"]["match_radius"]))
    e0[m[:, 0], m[:, 1]] = 1.0
    scale = float(cfg["matching"]["noise_scale"])
    rng = np.random.default_rng(0)
    x_t = initial_noise("rigid", rng, shape, scale)
    t_dtype = pipe.denoiser.dtype("t")
    out: dict[str, list[float]] = {k: [] for k in ("inf_rre", "inf_rte", "inf_ir", "train_rre", "train_rte", "train_ir")}
    for i, t in enumerate(schedule.timesteps[:-1]):
        ab = float(schedule.alpha_bar[t])
        x_train = (np.sqrt(ab) * e0 + np.sqrt(1.0 - ab) * rigid_noise(rng, shape, scale)).astype(np.float32)
        for tag, x in (("inf", x_t), ("train", x_train)):
            res = pipe.denoiser.run(x_t=x, t=np.array([t], dtype=t_dtype), **feats)
            rre, rte = errors(res["warp_src_to_ref"].astype(np.float64), gt)
            out[f"{tag}_rre"].append(rre)
            out[f"{tag}_rte"].append(rte)
            out[f"{tag}_ir"].append(mutual_inlier_ratio(res["x0_pred"], src_gt, ref_c))
            if tag == "inf":
                x0_pred = res["x0_pred"]
        x_t = ddim_step(schedule, i, x_t, x0_pred).astype(np.float32)
    out["gt_inlier_ratio_ceiling"] = [float(len(m)) / max(1, min(shape))]
    return out


def summarise(rows: list[dict[str, list[float]]]) -> dict[str, Any]:
    a = {k: np.array([r[k] for r in rows]) for k in rows[0] if k != "gt_inlier_ratio_ceiling"}
    return {"pairs": len(rows),
            **{f"median_{k}": np.round(np.median(v, 0), 3).tolist() for k, v in a.items() if not k.endswith("_ir")},
            **{f"mean_{k}": np.round(v.mean(0), 4).tolist() for k, v in a.items() if k.endswith("_ir")},
            "share_warp_right_inf": np.round(((a["inf_rre"] < 15) & (a["inf_rte"] < 0.3)).mean(0), 3).tolist(),
            "share_warp_right_train": np.round(((a["train_rre"] < 15) & (a["train_rte"] < 0.3)).mean(0), 3).tolist()}


def plot(res: dict[str, Any], path: Path) -> None:
    plt = pyplot()
    if plt is None:
        return
    ts = res["timesteps"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for split, s in res["splits"].items():
        label = split.replace("synthetic_overlap_", "overlap ")
        axes[0].plot(ts, s["share_warp_right_train"], "--", label=f"{label}: training input")
        axes[0].plot(ts, s["share_warp_right_inf"], "-", label=f"{label}: inference")
        axes[1].plot(ts, s["mean_train_ir"], "--", label=f"{label}: training input")
        axes[1].plot(ts, s["mean_inf_ir"], "-", label=f"{label}: inference")
    axes[0].set(title="pose g_theta reads off x_t is right (RRE<15°, RTE<0.3 m)", xlabel="t", ylabel="share of pairs")
    axes[1].set(title="inlier ratio of x0_pred's mutual maxima", xlabel="t", ylabel="mean")
    for ax in axes:
        ax.invert_xaxis()
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR, help="default: the service's")
    ap.add_argument("--pairs-per-split", type=int, default=40)
    ap.add_argument("--steps", type=int, default=20, help="DDIM steps S of the diagnosed chain")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "steps_diagnosis.json")
    args = ap.parse_args()
    from tqdm import tqdm
    pipe = RegistrationPipeline.load(args.model_dir, threads=args.threads)
    schedule = DdimSchedule.from_manifest(pipe.manifest.data["schedule"], args.steps)
    rng = np.random.default_rng(2026)                      # the seed bench/steps.py draws its pairs with
    splits = {"synthetic_overlap_10_30": synthetic_pairs(args.pairs_per_split, 0.1, 0.3, rng),
              "synthetic_overlap_30_100": synthetic_pairs(args.pairs_per_split, 0.3, 1.01, rng)}
    res: dict[str, Any] = {"timesteps": [int(t) for t in schedule.timesteps[:-1]], "splits": {}}
    for name, pairs in splits.items():
        rows = [diagnose(pipe, p, schedule) for p in tqdm(pairs, desc=name, unit="pair")]
        res["splits"][name] = summarise(rows)
        res["splits"][name]["mean_gt_inlier_ratio_ceiling"] = float(np.mean([r["gt_inlier_ratio_ceiling"][0] for r in rows]))
    res["meta"] = {"model": pipe.manifest.data["model_name"], "version": pipe.manifest.version,
                   "num_steps": args.steps, "machine": machine(),
                   "command": "python bench/steps_diagnosis.py " + " ".join(sys.argv[1:])}
    write_results(res, args.out, plot)
    for name, s in res["splits"].items():
        print(name, "warp right (inference)", s["share_warp_right_inf"][::5], "(training input)",
              s["share_warp_right_train"][::5])


if __name__ == "__main__":
    main()
