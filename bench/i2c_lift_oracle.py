"""How good must a monocular depth net be for the RGB-only route "depth" of mode=image_to_cloud (issue #5)?

    python bench/i2c_lift_oracle.py --samples 20 --depth-model-dir runs/diffreg-depth-0.1.0
        # -> bench/results/i2c_lift_oracle.json and .png

The route's own code (``ImageToCloudPipeline`` route "depth": edge mask, back-projection, the rigid model,
``pose.scale_icp``) is fed depth maps of known quality instead of the net's: the samples' true depth (their
simulated Kinect depth) at the net's 160 x 120, then degraded the way a net's prediction is wrong:

    oracle             true depth, subsampled to 160 x 120 (a perfect net at the net's resolution)
    blur               its log depth blurred with sigma = 2 px (a net's soft edges)
    blur_scale         blur, then the whole map 8 % too close (a net's metric-scale error)
    blur_scale_warp    blur_scale times a smooth +-6 % warp across the image (a net's low-frequency error)
    net                the trained depth net itself (``--depth-model-dir``, when given)

Each answer is scored as bench/image_to_cloud.py does (RMSE < 0.1 m over the cloud points); the same held-out
samples (``models.data.rgbd.TEST_SEEDS``, 640x480, 200 k-point clouds) for every row. The route's parameters
were chosen on training-range views (seeds 90,000..), not on these.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import load_average, machine, pyplot, write_results  # noqa: E402
from bench.image_to_cloud import RMSE_MAX, pose_errors, synthetic_cases  # noqa: E402
from service.pipeline import RegistrationPipeline  # noqa: E402
from service.pipeline.image_to_cloud import ImageToCloudPipeline  # noqa: E402
from service.pipeline.images import Intrinsics  # noqa: E402
from service.settings import DEFAULT_MODEL_DIR  # noqa: E402

NET_SIZE = (160, 120)


class FixedDepth:
    """Stands in for ``MonoDepthModel``: returns a given depth map (at the net's size) for the next request."""

    def __init__(self, manifest: Any) -> None:
        self.manifest = manifest
        self.depth: np.ndarray | None = None

    def predict(self, image: np.ndarray, k: Intrinsics) -> tuple[np.ndarray, Intrinsics, float]:
        assert self.depth is not None
        h, w = image.shape[:2]
        dh, dw = self.depth.shape
        sx, sy = dw / w, dh / h
        return self.depth, Intrinsics(k.fx * sx, k.fy * sy, (k.cx + 0.5) * sx - 0.5, (k.cy + 0.5) * sy - 0.5), 0.0


def oracle_depth(depth_mm: np.ndarray) -> np.ndarray:
    """True depth (uint16 mm, 0 invalid) -> metres at 160 x 120: the pixels whose centres land on the small
    grid ((u + 0.5) s - 0.5 = integer), 0 kept as invalid."""
    h, w = depth_mm.shape
    fy, fx = h // NET_SIZE[1], w // NET_SIZE[0]
    return depth_mm[fy // 2::fy, fx // 2::fx][:NET_SIZE[1], :NET_SIZE[0]].astype(np.float64) / 1000.0


def degrade(z: np.ndarray, kind: str, rng: np.random.Generator) -> np.ndarray:
    from scipy.ndimage import gaussian_filter
    valid = z > 0
    if kind == "oracle":
        return z
    fill = np.where(valid, z, np.median(z[valid]))
    out = np.exp(gaussian_filter(np.log(fill), 2.0))
    if kind in ("blur_scale", "blur_scale_warp"):
        out = out * 0.92
    if kind == "blur_scale_warp":
        yy, xx = np.mgrid[0:z.shape[0], 0:z.shape[1]] / float(z.shape[1])
        out = out * (1 + 0.06 * np.sin(2 * np.pi * (0.7 * xx + rng.uniform()))
                     * np.cos(2 * np.pi * (0.6 * yy + rng.uniform())))
    return np.where(valid, out, 0.0)


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    rmse = np.array([r["rmse"] for r in rows])
    ok = rmse < RMSE_MAX
    return {"pairs": len(rows), "recall": float(ok.mean()), "median_rmse_m": float(np.median(rmse)),
            "median_rre_deg": float(np.median([r["rre"] for r in rows])),
            "median_depth_scale_correction": float(np.median([r["scale"] for r in rows])),
            "median_time_s": float(np.median([r["time_s"] for r in rows]))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR, help="rigid model")
    ap.add_argument("--depth-model-dir", type=Path, default=None, help="also measure this depth net ('net' row)")
    ap.add_argument("--samples", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "i2c_lift_oracle.json")
    args = ap.parse_args()
    from service.pipeline.manifest import ModelManifest
    from service.pipeline.mono_depth import MonoDepthModel

    rigid = RegistrationPipeline.load(args.model_dir, threads=args.threads)
    fixed = FixedDepth(rigid.manifest)
    pipes: dict[str, tuple[ImageToCloudPipeline, Callable[[dict[str, Any], np.random.Generator], None]]] = {}
    for kind in ("oracle", "blur", "blur_scale", "blur_scale_warp"):
        def feed(case: dict[str, Any], rng: np.random.Generator, kind: str = kind) -> None:
            fixed.depth = degrade(oracle_depth(case["depth"]), kind, rng).astype(np.float32)
        pipes[kind] = (ImageToCloudPipeline(rigid, None, fixed), feed)  # type: ignore[arg-type]
    net_info = None
    if args.depth_model_dir is not None:
        net = MonoDepthModel(ModelManifest.load(args.depth_model_dir), args.threads)
        net_info = {"model_name": net.manifest.model_name, "version": net.manifest.version}
        pipes["net"] = (ImageToCloudPipeline(rigid, None, net), lambda case, rng: None)

    cases = synthetic_cases(args.samples, 640, 480, 200_000)
    rows: dict[str, list[dict[str, Any]]] = {k: [] for k in pipes}
    per_pair = []
    for i, case in enumerate(cases):
        entry: dict[str, Any] = {"name": case["name"], "overlap": round(case["overlap"], 4)}
        for kind, (pipe, feed) in pipes.items():
            feed(case, np.random.default_rng([case["seed"], 7]))
            t0 = time.perf_counter()
            r = pipe.register(case["image"], case["cloud"], case["k"], seed=0, rgb_route="depth")
            dt = time.perf_counter() - t0
            e = pose_errors(r.transformation, case["gt"], case["cloud"])
            row = {**e, "scale": float(r.depth_scale_correction or 1.0), "time_s": dt, "status": r.status}
            rows[kind].append(row)
            entry[kind] = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}
        per_pair.append(entry)
        print(f"[{i + 1}/{len(cases)}] {case['name']}  " + "  ".join(
            f"{k}: {entry[k]['rmse']:.3f} m" for k in pipes), flush=True)
    results = {"splits": {"synthetic_640x480": {k: summarise(v) for k, v in rows.items()}},
               "per_pair": {"synthetic_640x480": per_pair},
               "meta": {"rigid_model": {"model_name": rigid.manifest.model_name, "version": rigid.manifest.version},
                        "depth_model": net_info, "net_size": list(NET_SIZE), "samples": args.samples,
                        "ort_threads": args.threads, "machine": machine(), "load_average_at_end": load_average(),
                        "criteria": f"RMSE < {RMSE_MAX} m over the cloud points (est vs GT camera frame)",
                        "command": "python bench/i2c_lift_oracle.py " + " ".join(sys.argv[1:])}}
    for k, v in results["splits"]["synthetic_640x480"].items():
        print(f"{k}: recall {v['recall'] * 100:.1f} %, median RMSE {v['median_rmse_m']:.3f} m, "
              f"scale {v['median_depth_scale_correction']:.3f}")
    write_results(results, args.out, plot)


def plot(results: dict[str, Any], path: Path) -> None:
    plt = pyplot()
    if plt is None:
        return
    s = results["splits"]["synthetic_640x480"]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.bar(list(s), [v["recall"] * 100 for v in s.values()])
    ax.set_ylabel("recall (RMSE < 0.1 m), %")
    ax.set_ylim(0, 105)
    ax.set_title("RGB-only route depth fed depth of known quality")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
