"""Where the RGB-only route "matching" answers wrong, could the plan have told? (issue #5)

    python bench/i2c_plan_support_probe.py --choice bench/results/i2c_choice_probe-120-fast-0.2.5.json
        # -> bench/results/i2c_plan_support_probe.json (no plot: a table of a few dozen views)

Takes the development views of a ``bench/i2c_choice_probe.py`` results file where its variant (``--variant``,
default ``served``) answered wrong (RMSE >= 0.1 m), and the first ``--right`` views it answered right as a control,
re-runs the route on them under ``--pose`` (overrides of the served pose settings; the default is the choice by
the colours alone, as served when the committed file ran) and reports, for the answer and for the ground truth
(as given and after one full photometric refinement from it):

* ``explained``: how much of the image the cloud's colours explain there (the R^2 the choice and status read);
* ``support``: the plan's support of the pose (``plan_pnp.plan_support`` with the route's own settings, on the
  plan of the chain the route answered from);

and, among the PnP's raw hypotheses (P3P on the plan's candidates, before the count keeps ``keep`` of them), how
many lie within 10 degrees / 0.3 m of the truth and the best count rank among those. If the truth has more
support than the answer where it explains less, the plan knew better than the colours.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import load_average, machine, write_results  # noqa: E402
from bench.i2c_choice_probe import DEV_SEEDS  # noqa: E402
from bench.image_to_cloud import pose_errors, synthetic_cases  # noqa: E402

COLOURS_ONLY = {"photometric_plan_weight": 0.0, "photometric_with_pick": False}
NEAR_DEG, NEAR_M = 10.0, 0.3


def near_hypotheses(args: tuple[Any, ...], kw: dict[str, Any], t_true: np.ndarray) -> dict[str, int]:
    """The raw P3P hypotheses of one plan_pnp call (its positional args and settings): how many, how many near
    t_true (centred cloud frame), and the best count rank among those (-1: none)."""
    from service.pipeline.plan_pnp import counted_hypotheses
    plan, pix, sp, kk, thr, seed = args[:6]
    rh = counted_hypotheses(np.asarray(plan, np.float64), pix, sp, kk, thr, seed, int(kw["hypotheses"]),
                            int(kw["per_row"]), int(kw["score_top"]))     # plan_pnp's own draw and count
    rs, ts = rh.rs, rh.ts
    turn = np.degrees(np.arccos(np.clip((np.einsum("hij,ij->h", rs, t_true[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
    centres = -np.einsum("hji,hj->hi", rs, ts)
    near = (turn < NEAR_DEG) & (np.linalg.norm(centres + t_true[:3, :3].T @ t_true[:3, 3], axis=1) < NEAR_M)
    rank = np.argsort(np.argsort(-rh.counts, kind="stable"), kind="stable")
    return {"hypotheses": int(len(rs)), "near_truth": int(near.sum()),
            "best_near_rank": int(rank[near].min()) if near.any() else -1}


def main() -> None:
    import cv2

    import service.pipeline.image_to_cloud as itc
    from service.pipeline.image_to_cloud import I2CModel, ImageToCloudPipeline
    from service.pipeline.photometric import PHOTOMETRIC_DEFAULTS, refine_photometric
    from service.pipeline.plan_pnp import heaviest, plan_support
    from service.pipeline.pose import make_transform

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--choice", type=Path, required=True, help="a bench/i2c_choice_probe.py results file")
    ap.add_argument("--variant", default="served")
    ap.add_argument("--pose", type=json.loads, default=COLOURS_ONLY,
                    help="JSON overrides of the served pose settings for the re-run (default: the colours alone)")
    ap.add_argument("--right", type=int, default=18, help="right answers to take as a control")
    ap.add_argument("--model-dir", type=Path, default=ROOT / "artifacts" / "diffreg-i2c-0.2.5")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "i2c_plan_support_probe.json")
    args = ap.parse_args()
    choice = json.loads(args.choice.read_text())
    wrong = {v["name"] for v in choice["per_view"] if v[args.variant]["rmse"] >= 0.1}
    right = [v["name"] for v in choice["per_view"] if v[args.variant]["rmse"] < 0.1][:args.right]
    cv2.setNumThreads(1)
    m = I2CModel.load(args.model_dir, args.threads)
    m.pose_cfg = {**m.pose_cfg, **choice["meta"]["variants"][args.variant], **args.pose}
    pipe = ImageToCloudPipeline(None, m)
    calls: list[tuple[tuple[Any, ...], dict[str, Any], Any]] = []
    served_plan_pnp = itc.plan_pnp

    def recording(*a: Any, **kw: Any) -> Any:
        out = served_plan_pnp(*a, **kw)
        calls.append((a, kw, out))
        return out

    itc.plan_pnp = recording
    # every view of that run is generated: the clouds are resampled by one generator running through the views in
    # order, so only the whole sequence gives the clouds the probe saw
    cases = [c for c in synthetic_cases(len(choice["per_view"]), 640, 480, 200_000, start=0, seeds=DEV_SEEDS)
             if c["name"] in wrong or c["name"] in right]
    rows: list[dict[str, Any]] = []
    try:
        for c in cases:
            colors = c["cloud_colors"].astype(np.float64) / 255.0
            calls.clear()
            r = pipe._rgb(c["image"], c["cloud"], c["k"], None, 0, 3, lambda *a: None, colors)
            a, kw, pp = max(calls, key=lambda x: x[2].score)                # the chain the route answered from
            plan, pix, sp, kk, thr = a[:5]
            heavy = heaviest(np.asarray(plan, np.float64), int(kw["score_top"]))
            sigma = max(1e-6, float(kw["sigma_frac"]) * float(thr))
            shift = make_transform(np.eye(3), c["cloud"].mean(0))            # the route's centred cloud frame
            img, k, pts = c["image"].astype(np.float32) / 255.0, c["k"].matrix(), c["cloud"] - c["cloud"].mean(0)

            def support(t: np.ndarray) -> float:
                return float(plan_support(t[None, :3, :3], t[None, :3, 3], heavy, pix, sp, kk, sigma)[0][0])

            def refined(t: np.ndarray, iterations: int) -> Any:
                return refine_photometric(t, img, k, pts, colors, cv2,
                                          **{**PHOTOMETRIC_DEFAULTS, "photometric_iterations": iterations})

            t_ans, t_true = r.transformation @ shift, c["gt"] @ shift
            at_true = refined(t_true, 12)
            row: dict[str, Any] = {
                "name": c["name"], "answer": pose_errors(r.transformation, c["gt"], c["cloud"]), "status": r.status,
                "answer_explained": refined(t_ans, 0).explained, "answer_support": support(t_ans),
                "truth_explained": refined(t_true, 0).explained, "truth_support": support(t_true),
                "truth_refined_explained": at_true.explained, "truth_refined_support": support(at_true.transformation),
                "truth_refined": pose_errors(at_true.transformation @ np.linalg.inv(shift), c["gt"], c["cloud"]),
                **near_hypotheses(a, kw, t_true), "keep": int(kw["keep"])}
            rows.append(row)
            print(f"{c['name']} rmse {row['answer']['rmse']:.3f}  answer: explained {row['answer_explained']:.3f} "
                  f"support {row['answer_support']:.2f} | refined truth: {row['truth_refined_explained']:.3f} "
                  f"{row['truth_refined_support']:.2f} | near-truth hypotheses {row['near_truth']} "
                  f"(best rank {row['best_near_rank']})", flush=True)
    finally:
        itc.plan_pnp = served_plan_pnp

    def split(ok: bool) -> list[dict[str, Any]]:
        return [x for x in rows if (x["answer"]["rmse"] < 0.1) == ok]

    def ratio(x: dict[str, Any]) -> float:
        return x["truth_refined_support"] / max(x["answer_support"], 1e-12)

    bad, good = split(False), split(True)
    summary = {
        "wrong": len(bad), "right": len(good),
        "wrong_truth_support_higher": int(sum(ratio(x) > 1.05 for x in bad)),
        "wrong_support_within_5pc": int(sum(abs(ratio(x) - 1.0) <= 0.05 for x in bad)),
        "wrong_truth_explains_less": int(sum(x["truth_refined_explained"] < x["answer_explained"] - 0.005 for x in bad)),
        "wrong_truth_support_higher_and_explains_less": int(sum(
            ratio(x) > 1.05 and x["truth_refined_explained"] < x["answer_explained"] - 0.005 for x in bad)),
        "wrong_with_near_truth_hypotheses": int(sum(x["near_truth"] > 0 for x in bad)),
        "wrong_near_truth_kept": int(sum(0 <= x["best_near_rank"] < x["keep"] for x in bad)),
        "right_support_within_5pc": int(sum(abs(ratio(x) - 1.0) <= 0.05 for x in good)),
        "max_support_ratio_wrong": float(max((ratio(x) for x in bad), default=float("nan")))}
    print(summary)
    write_results({"summary": summary, "per_view": rows, "meta": {
        "views": f"the wrong answers (RMSE >= 0.1 m) of {args.choice.name}, variant {args.variant}, and its first "
                 f"{args.right} right ones", "model": m.manifest.info(), "pose_overrides": args.pose,
        "criteria": "explained: R^2 of the image colours at the visible cloud points (320 px, z-buffered); support: "
                    "plan_pnp.plan_support on the answering chain's plan; refined truth: one refine_photometric "
                    f"with the served defaults; near: within {NEAR_DEG} degrees and {NEAR_M} m of the truth; higher: "
                    "by more than 5 %; explains less: by more than 0.005",
        "machine": machine(), "load_average_at_end": load_average(),
        "command": "python bench/i2c_plan_support_probe.py " + " ".join(sys.argv[1:])}}, args.out)


if __name__ == "__main__":
    main()
