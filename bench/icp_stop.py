"""What the point-to-plane ICP stop (a step moving no point by more than ICP_TOLERANCE_VOXELS of the voxel)
costs and saves, against running to the 1 um / 0.1 urad stop, on the real 3DMatch pairs.

    python bench/icp_stop.py          # -> bench/results/icp_stop.json

Pairs: the five real pairs as given plus each moved by 2 random motions (bench/rigid.py's real_pairs; the
data is read from ../shared/data/real at run time). For each pair both settings run the whole request; the
JSON has the ICP iterations, the refine stage's time and how far apart the two answers are (rotation,
translation, and the largest displacement of a source point between them).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import service.pipeline as sp  # noqa: E402
import service.pipeline.pose as pose  # noqa: E402
from bench.common import run_meta, write_results  # noqa: E402
from bench.rigid import REAL, real_pairs  # noqa: E402
from service.pipeline import RegistrationPipeline  # noqa: E402
from service.pipeline.hypotheses import pose_distance  # noqa: E402
from service.settings import DEFAULT_MODEL_DIR  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR)
    ap.add_argument("--motions", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "icp_stop.json")
    args = ap.parse_args()
    if not (REAL / "pairs.json").exists():
        sys.exit(f"{REAL} not found: this benchmark needs the real pairs")
    pipe = RegistrationPipeline.load(args.model_dir, threads=args.threads)
    rng = np.random.default_rng(7)
    pairs = real_pairs(rng, 0) + real_pairs(rng, args.motions)
    iters: list[int] = []
    orig = pose.rotvec_to_matrix

    def counting(w: np.ndarray) -> np.ndarray:                    # called once per point-to-plane iteration
        iters[-1] += 1
        return orig(w)
    pose.rotvec_to_matrix = counting
    default_tol = sp.ICP_TOLERANCE_VOXELS
    rows: list[dict[str, Any]] = []
    for p in pairs:
        row: dict[str, Any] = {"name": p["name"]}
        out = {}
        for label, tol in (("to_1um", 0.0), ("default_stop", default_tol)):
            sp.ICP_TOLERANCE_VOXELS = tol
            iters.append(0)
            r = pipe.register(p["src"], p["ref"])
            out[label] = r.transformation
            row[label] = {"icp_iterations": iters[-1], "refine_ms": r.timings_ms["refine"]}
        sp.ICP_TOLERANCE_VOXELS = default_tol
        rot, tr = pose_distance(out["to_1um"], out["default_stop"])
        src = p["src"]
        a = src @ out["to_1um"][:3, :3].T + out["to_1um"][:3, 3]
        b = src @ out["default_stop"][:3, :3].T + out["default_stop"][:3, 3]
        row["difference"] = {"rotation_deg": rot, "translation_m": tr,
                             "max_point_displacement_m": float(np.linalg.norm(a - b, axis=1).max())}
        rows.append(row)
        print(p["name"], row, flush=True)
    pose.rotvec_to_matrix = orig
    summary = {label: {"median_icp_iterations": float(np.median([r[label]["icp_iterations"] for r in rows])),
                       "median_refine_ms": float(np.median([r[label]["refine_ms"] for r in rows]))}
               for label in ("to_1um", "default_stop")}
    summary["max_difference"] = {k: max(r["difference"][k] for r in rows)
                                 for k in ("rotation_deg", "translation_m", "max_point_displacement_m")}
    summary["fewer_iterations"] = [int(np.min(d := [r["to_1um"]["icp_iterations"] - r["default_stop"]["icp_iterations"]
                                                    for r in rows])), int(np.max(d))]
    print(summary)
    meta = run_meta(pipe.manifest, pairs=len(rows), icp_tolerance_voxels=default_tol, ort_threads=args.threads)
    write_results({"summary": summary, "per_pair": rows, "meta": meta}, args.out)


if __name__ == "__main__":
    main()
