"""Image-to-cloud benchmark (issue #5): camera pose of an image in a point cloud, RGB-D and RGB only.

    python bench/image_to_cloud.py --threads 1       # -> bench/results/image_to_cloud.json and .png
    python bench/image_to_cloud.py --samples 10      # quicker

Every diffreg answer is a real ``POST /register`` with ``mode=image_to_cloud`` through the service app,
in process (multipart upload of PNG image, 16-bit PNG depth and binary PLY cloud, decoding, parsing, the
pipeline, the JSON answer); the time is that of the whole request.

Splits:
  * synthetic: held-out procedural RGB-D samples (``models.data.rgbd.TEST_SEEDS``, never trained on) at
    640x480; each fused cloud is resampled to exactly --cloud-points points (a random subset, or all points
    plus copies with 3 mm jitter when it has fewer), the size issue #5 times;
  * real_7scenes: the three real 7-Scenes pairs in ../shared/data/real/7scenes_redkitchen_2d3d (read at run
    time, never copied); they start close to aligned (2-9 deg, 6-22 cm), so
  * real_7scenes_moved: the same pairs with the cloud moved by --real-motions random rigid motions each
    (rotation uniform over SO(3), up to 2 m), so that an answer near the identity cannot pass.
Methods: diffreg RGB-D (depth back-projected, rigid 3D-3D model), diffreg RGB only by route "depth" (the
monocular depth net's prediction lifted, then the rigid model and a scale-aware ICP; ``diffreg_rgb``, the
service default) and by route "matching" (learned 2D-3D model + PnP; ``diffreg_rgb_matching``), each when its
model exists, and in the same run the classical reference for RGB-D: the same
back-projected depth registered to the cloud by Open3D FPFH + RANSAC (and + ICP), bench/rigid.py's recipe.
Metrics (2D3D-MATR / Diff-Reg protocol): registration recall = RMSE < 0.1 m over the cloud points between
the estimated and the GT camera-frame positions; RRE, RTE of T_cloud_to_camera; inlier ratio = share of the
method's correspondences whose pixel, back-projected with the frame's depth and moved by the GT, lies within
0.1 m of its cloud point (3-D distance, as the rigid bench); median time per request.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

ROOT = Path(__file__).resolve().parents[1]


def _threads_from_argv() -> str:
    for i, a in enumerate(sys.argv):
        if a == "--threads" and i + 1 < len(sys.argv):
            return sys.argv[i + 1]
        if a.startswith("--threads="):
            return a.split("=", 1)[1]
    return "2"


os.environ.setdefault("OMP_NUM_THREADS", _threads_from_argv())   # Open3D's OpenMP, before it is imported
# numpy's OpenBLAS on one thread, as the deployments (docker/compose.yaml, deploy/k8s) and `make serve` run it: its
# GEMMs here are small, and in scratch A/B runs on 8 benchmark views a second BLAS thread took 25 % more CPU for a
# slower route matching (median request 1.80-1.86 s against 1.95-1.97 s, three runs each, session 29); RGB-D was
# the same within the noise
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(ROOT))

from bench.common import load_average, machine, pyplot, recall_bars, write_results  # noqa: E402
sys.path.insert(0, str(ROOT / "bench"))

from rigid import run_open3d  # noqa: E402

from models.data.trust_pairs import random_motion  # noqa: E402
from service.errors import ModelContractError  # noqa: E402
from service.pipeline.image_to_cloud import backproject  # noqa: E402
from service.pipeline.images import Intrinsics  # noqa: E402
from service.pipeline.pose import rotation_error_deg  # noqa: E402
from service.settings import DEFAULT_DEPTH_MODEL_DIR, DEFAULT_I2C_MODEL_DIR, DEFAULT_MODEL_DIR  # noqa: E402

REAL = ROOT.parent / "shared" / "data" / "real" / "7scenes_redkitchen_2d3d"
RMSE_MAX, INLIER_DIST = 0.1, 0.1


# ------------------------------------------------------------------------------------------------- data

def _png(a: np.ndarray) -> bytes:
    from PIL import Image
    b = io.BytesIO()
    Image.fromarray(a).save(b, format="PNG")
    return b.getvalue()


def _ply(points: np.ndarray, colors: np.ndarray | None = None) -> bytes:
    """Binary PLY of float x, y, z (+ uchar red, green, blue when ``colors`` (n, 3) uint8 is given)."""
    props = ["float x", "float y", "float z"] + (["uchar red", "uchar green", "uchar blue"] if colors is not None else [])
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(points)}\n"
            + "".join(f"property {p}\n" for p in props) + "end_header\n")
    if colors is None:
        return head.encode() + np.asarray(points, "<f4").tobytes()
    rec = np.zeros(len(points), np.dtype([("xyz", "<f4", 3), ("rgb", "u1", 3)]))
    rec["xyz"], rec["rgb"] = points, colors
    return head.encode() + rec.tobytes()


def resample(cloud: np.ndarray, n: int, rng: np.random.Generator, colors: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray | None]:
    """Exactly n points: a random subset, or every point plus jittered (3 mm) copies of random ones; the
    colours (n, 3) follow their points."""
    if n <= 0 or len(cloud) == n:
        return cloud, colors
    if len(cloud) > n:
        keep = np.sort(rng.choice(len(cloud), n, replace=False))
        return cloud[keep], None if colors is None else colors[keep]
    pick = rng.choice(len(cloud), n - len(cloud))
    extra = cloud[pick] + rng.normal(0.0, 0.003, (n - len(cloud), 3))
    return np.concatenate([cloud, extra]), None if colors is None else np.concatenate([colors, colors[pick]])


def synthetic_cases(count: int, width: int, height: int, cloud_points: int, start: int = 0,
                    seeds: range | None = None) -> list[dict[str, Any]]:
    """Views seeds[start:start + count] (default seeds: the held-out TEST_SEEDS; the benchmark's are start = 0),
    clouds resampled."""
    from models.data.rgbd import TEST_SEEDS, make_rgbd_sample
    out = []
    rng = np.random.default_rng(505 + start)
    for seed in (TEST_SEEDS if seeds is None else seeds)[start:start + count]:
        t0 = time.perf_counter()
        s = make_rgbd_sample(seed, width, height)
        cloud, colors = resample(s.cloud, cloud_points, rng, s.cloud_colors)
        k = Intrinsics(float(s.K[0, 0]), float(s.K[1, 1]), float(s.K[0, 2]), float(s.K[1, 2]))
        out.append({"name": f"rgbd_{seed}", "seed": seed, "image": s.image, "depth": s.depth, "cloud": cloud,
                    "cloud_colors": colors, "k": k,
                    "depth_scale": 1000.0, "gt": s.T_cloud_to_camera, "overlap": s.overlap,
                    "cloud_points_generated": len(s.cloud)})
        print(f"  generated {seed}: {len(s.cloud)} -> {len(cloud)} points, overlap {s.overlap:.2f} "
              f"({time.perf_counter() - t0:.1f} s)", flush=True)
    return out


def add_view_arguments(ap: argparse.ArgumentParser, seeds: str, first: int, threads: int) -> None:
    """The view-sweep options of the RGB-D probes: --model-dir, --seeds train|test, --first, --views, --threads."""
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR)
    ap.add_argument("--seeds", choices=("train", "test"), default=seeds,
                    help="train: development views (TRAIN_SEEDS); test: held-out views (TEST_SEEDS)")
    ap.add_argument("--first", type=int, default=first, help="first view: SEEDS[first]")
    ap.add_argument("--views", type=int, default=120)
    ap.add_argument("--threads", type=int, default=threads, help="the service's ORT threads")


def view_cases(args: argparse.Namespace) -> tuple[list[dict[str, Any]], str]:
    """The 640x480 views with 200 k-point clouds that add_view_arguments' options name, and their description."""
    from models.data.rgbd import TEST_SEEDS, TRAIN_SEEDS
    seeds = TRAIN_SEEDS if args.seeds == "train" else TEST_SEEDS
    name = f"models.data.rgbd.{args.seeds.upper()}_SEEDS[{args.first}:{args.first + args.views}]"
    return synthetic_cases(args.views, 640, 480, 200_000, start=args.first, seeds=seeds), name


def real_cases(motions: int) -> list[dict[str, Any]]:
    from PIL import Image

    from service.pipeline.parse import parse_cloud
    meta = json.loads((REAL / "pairs.json").read_text())
    intr = json.loads((REAL / "intrinsics.json").read_text())
    k = Intrinsics(intr["fx"], intr["fy"], intr["cx"], intr["cy"])
    rng = np.random.default_rng(2027)
    out = []
    for p in meta["pairs"]:
        image = np.asarray(Image.open(REAL / p["image"]).convert("RGB"))
        depth = np.asarray(Image.open(REAL / p["image_depth"]))
        cloud = parse_cloud((REAL / p["point_cloud"]).read_bytes(), p["point_cloud"])
        gt = np.asarray(p["T_cloud_to_camera"], np.float64)
        for m in range(max(1, motions)):
            c, g, name = cloud, gt, p["name"]
            if motions:
                mo = random_motion(rng)                                    # cloud' = M cloud
                c, g, name = cloud @ mo[:3, :3].T + mo[:3, 3], gt @ np.linalg.inv(mo), f"{p['name']}+moved{m}"
            out.append({"name": name, "image": image, "depth": depth, "cloud": c, "k": k,
                        "depth_scale": float(intr.get("depth_scale", 1000.0)), "gt": g, "overlap": None})
    return out


# ------------------------------------------------------------------------------------------------- metrics

def pose_errors(est: np.ndarray, gt: np.ndarray, cloud: np.ndarray) -> dict[str, float]:
    """RMSE over the cloud points (camera frame, est vs GT), RRE (deg), RTE (m)."""
    d = (cloud @ est[:3, :3].T + est[:3, 3]) - (cloud @ gt[:3, :3].T + gt[:3, 3])
    return {"rmse": float(np.sqrt((d ** 2).sum(1).mean())), "rre": rotation_error_deg(est[:3, :3], gt[:3, :3]),
            "rte": float(np.linalg.norm(est[:3, 3] - gt[:3, 3]))}


def pixel_inlier_ratio(rows: np.ndarray, case: dict[str, Any]) -> float:
    """Share of [u, v, cloud index, ...] rows whose pixel, back-projected with the frame's depth and moved into
    the cloud frame by the GT, lies within INLIER_DIST of the cloud point (rows on pixels without depth are
    left out)."""
    if len(rows) == 0:
        return 0.0
    depth, k = case["depth"], case["k"]
    u = np.clip(np.round(rows[:, 0]).astype(int), 0, depth.shape[1] - 1)
    v = np.clip(np.round(rows[:, 1]).astype(int), 0, depth.shape[0] - 1)
    z = depth[v, u].astype(np.float64) / case["depth_scale"]
    ok = (depth[v, u] > 0) & (depth[v, u] < 65535)
    if not ok.any():
        return 0.0
    cam = np.stack([(rows[:, 0] - k.cx) / k.fx * z, (rows[:, 1] - k.cy) / k.fy * z, z], 1)[ok]
    gi = np.linalg.inv(case["gt"])
    p_cloud = cam @ gi[:3, :3].T + gi[:3, 3]
    q = case["cloud"][rows[ok, 2].astype(int)]
    return float((np.linalg.norm(p_cloud - q, axis=1) < INLIER_DIST).mean())


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    if not rows:
        return {"pairs": 0}
    rmse = np.array([r["rmse"] for r in rows])
    rre = np.array([r["rre"] for r in rows])
    rte = np.array([r["rte"] for r in rows])
    ok = rmse < RMSE_MAX
    irs = [r["ir"] for r in rows if r.get("ir") is not None]
    out = {"pairs": len(rows), "recall": float(ok.mean()), "median_rmse_m": float(np.median(rmse)),
           "median_rre_deg": float(np.median(rre)), "median_rte_m": float(np.median(rte)),
           "median_rre_deg_ok": float(np.median(rre[ok])) if ok.any() else None,
           "median_rte_m_ok": float(np.median(rte[ok])) if ok.any() else None,
           "mean_inlier_ratio": float(np.mean(irs)) if irs else None,
           "median_time_s": float(np.median([r["time_s"] for r in rows]))}
    if any("pipeline_s" in r for r in rows):
        out["median_pipeline_s"] = float(np.median([r["pipeline_s"] for r in rows if "pipeline_s" in r]))
    if any("reproj_px" in r for r in rows):
        vals = [r["reproj_px"] for r in rows if r.get("reproj_px") is not None]
        out["median_reprojection_error_px"] = float(np.median(vals)) if vals else None
        out["median_num_inliers"] = float(np.median([r["num_inliers"] for r in rows]))
    status = [(r["status"], bool(o)) for r, o in zip(rows, ok) if r.get("status")]
    if status:                                                            # how far the status can be trusted
        out["status_counts"] = {k: sum(1 for st, _ in status if st == k) for k in ("ok", "uncertain", "failed")}
        out["right_when_ok"] = float(np.mean([o for st, o in status if st == "ok"])) \
            if any(st == "ok" for st, _ in status) else None
    scales = [r["scale"] for r in rows if r.get("scale") is not None]
    if scales:                                                            # route depth: the scale fitted
        out["median_depth_scale_correction"] = float(np.median(scales))
    return out


# ------------------------------------------------------------------------------------------------- methods

def _rigid_dir(model_dir: Path, notes: list[str]) -> Path:
    """The rigid model folder; when its calibration.json does not load (it is being refit), a temporary copy
    without it, so the poses can still be measured (this bench does not use the confidence)."""
    from service.pipeline import RegistrationPipeline
    try:
        RegistrationPipeline.load(model_dir, threads=1)
        return model_dir
    except ModelContractError as e:
        if "calibration" not in str(e):
            raise
        tmp = Path(tempfile.mkdtemp(prefix="i2c-bench-rigid-"))
        for f in model_dir.iterdir():
            if f.name != "calibration.json":
                shutil.copy2(f, tmp / f.name)
        notes.append(f"rigid calibration.json not loadable ({e}); measured without it (status/confidence absent)")
        return tmp


def make_client(model_dir: Path, i2c_dir: Path | None, threads: int, nonrigid_dir: Path | None = None,
                depth_dir: Path | None = None) -> Any:
    from fastapi.testclient import TestClient

    from service.main import create_app
    from service.settings import Settings
    settings = Settings(model_dir=model_dir, i2c_model_dir=i2c_dir or Path("none"),
                        depth_model_dir=depth_dir or Path("none"),
                        nonrigid_model_dir=nonrigid_dir or Path("none"),
                        ort_threads=threads, log_level="warning", request_timeout_s=600, max_upload_mb=500)
    return TestClient(create_app(settings), raise_server_exceptions=True)


def run_diffreg(client: Any, use_depth: bool, num_hypotheses: int | None, rgb_route: str | None = None
                ) -> Callable[[dict[str, Any]], dict[str, Any]]:
    def run(case: dict[str, Any]) -> dict[str, Any]:
        k = case["k"]
        files = {"image": ("rgb.png", case["image_png"]), "cloud": ("cloud.ply", case["cloud_ply"])}
        if use_depth:
            files["depth"] = ("depth.png", case["depth_png"])
        data = {"mode": "image_to_cloud", "intrinsics": json.dumps(k.as_dict()),
                "depth_scale": str(case["depth_scale"])}
        if num_hypotheses:
            data["num_hypotheses"] = str(num_hypotheses)
        if rgb_route:
            data["rgb_route"] = rgb_route
        t0 = time.perf_counter()
        r = client.post("/register", files=files, data=data)
        dt = time.perf_counter() - t0
        if r.status_code != 200:
            raise RuntimeError(f"{case['name']}: HTTP {r.status_code}: {r.text[:300]}")
        body = r.json()
        rows = np.asarray(body["correspondences"], np.float64).reshape(-1, 5)
        return {"T": np.asarray(body["transformation"]), "time_s": dt, "pipeline_s": body["timings_ms"]["total"] / 1e3,
                "ir": pixel_inlier_ratio(rows, case), "reproj_px": body.get("reprojection_error_px"),
                "num_inliers": body["num_inliers"], "registered": body["registered"],
                "scale": body.get("depth_scale_correction"), "status": body.get("status"),
                "timings_ms": body["timings_ms"],
                # route matching: what the status rule reads (explained) and what the choice did, so the rule can
                # be re-tuned from a results file
                **({"photometric": {k: body["photometric_refinement"].get(k) for k in
                                    ("kept", "explained", "chosen_rank", "changed_hypothesis")}}
                   if body.get("photometric_refinement") else {})}
    return run


def run_open3d_rgbd(icp: bool) -> Callable[[dict[str, Any]], dict[str, Any]]:
    """The depth back-projected as the service does (same subsample), then bench/rigid.py's Open3D recipe on
    (depth cloud -> cloud); its answer is T_camera_to_cloud, inverted."""
    o3d_run = run_open3d(icp=icp)

    def run(case: dict[str, Any]) -> dict[str, Any]:
        t0 = time.perf_counter()
        pts, _ = backproject(case["depth"], case["k"], case["depth_scale"])
        t_bp = time.perf_counter() - t0
        out = o3d_run({"src": pts, "ref": case["cloud"], "gt": np.linalg.inv(case["gt"])})
        return {"T": np.linalg.inv(out["T"]), "time_s": out["time_s"] + t_bp, "ir": out["ir"]}
    return run


def run_identity(case: dict[str, Any]) -> dict[str, Any]:
    return {"T": np.eye(4), "time_s": 0.0, "ir": None}


# ------------------------------------------------------------------------------------------------- main

def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR, help="rigid model (RGB-D path)")
    ap.add_argument("--i2c-model-dir", type=Path, default=DEFAULT_I2C_MODEL_DIR,
                    help="RGB-only model of route matching, if present")
    ap.add_argument("--depth-model-dir", type=Path, default=DEFAULT_DEPTH_MODEL_DIR,
                    help="RGB-only model of route depth, if present")
    ap.add_argument("--samples", type=int, default=40, help="synthetic held-out samples")
    ap.add_argument("--start", type=int, default=0, help="first synthetic view: TEST_SEEDS[start] (0: the benchmark's "
                    "40; views 0-79 took part in choices, bench/icp_methods.py; from 80 on none has)")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--cloud-points", type=int, default=200_000, help="synthetic clouds resampled to this size")
    ap.add_argument("--real-motions", type=int, default=5, help="random motions per real pair (moved split)")
    ap.add_argument("--hypotheses", type=int, default=None, help="num_hypotheses (default: the server's)")
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads (and OMP for Open3D)")
    ap.add_argument("--no-open3d", action="store_true")
    ap.add_argument("--no-real", action="store_true", help="synthetic split only")
    ap.add_argument("--max-superpoints", type=int, default=None, help="a probe: the rigid model (RGB-D path) run "
                    "with this superpoint cap per cloud instead of its manifest's (bench/rigid_superpoints_probe.py)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "image_to_cloud.json")
    args = ap.parse_args()

    notes: list[str] = []
    rigid_dir = _rigid_dir(args.model_dir, notes)
    i2c_dir = args.i2c_model_dir if (args.i2c_model_dir / "manifest.json").is_file() else None
    depth_dir = args.depth_model_dir if (args.depth_model_dir / "manifest.json").is_file() else None
    if i2c_dir is None:
        notes.append(f"no i2c model in {args.i2c_model_dir}: RGB-only route matching not measured")
    if depth_dir is None:
        notes.append(f"no depth model in {args.depth_model_dir}: RGB-only route depth not measured")
    i2c_needs_color = i2c_dir is not None and bool(json.loads((i2c_dir / "manifest.json").read_text())
                                                   ["config"].get("fusion", {}).get("cloud_color", False))
    if i2c_needs_color:
        notes.append("route matching's model matches colours (fusion.cloud_color): the synthetic clouds are sent "
                     "with their colours (PLY red, green, blue); the real 7-Scenes clouds have none, so it is not "
                     "measured on them")
    client = make_client(rigid_dir, i2c_dir, args.threads, depth_dir=depth_dir)
    client.__enter__()                                                     # runs the lifespan (loads the models)
    models = client.get("/models").json()
    if args.max_superpoints is not None:                                   # the RGB-D path's rigid pipeline
        client.app.state.pipeline.config["preprocess"]["max_superpoints"] = args.max_superpoints
    methods: dict[str, Callable[[dict[str, Any]], dict[str, Any]]] = {
        "diffreg_rgbd": run_diffreg(client, True, args.hypotheses)}
    if depth_dir is not None:
        methods["diffreg_rgb"] = run_diffreg(client, False, args.hypotheses, "depth")
    if i2c_dir is not None:
        methods["diffreg_rgb_matching"] = run_diffreg(client, False, args.hypotheses, "matching")
    if not args.no_open3d:
        methods["open3d_fpfh_ransac_rgbd"] = run_open3d_rgbd(icp=False)
        methods["open3d_fpfh_ransac_icp_rgbd"] = run_open3d_rgbd(icp=True)
    methods["identity"] = run_identity

    splits: dict[str, list[dict[str, Any]]] = {}
    print("generating synthetic samples", flush=True)
    splits["synthetic_640x480"] = synthetic_cases(args.samples, args.width, args.height, args.cloud_points,
                                                  start=args.start)
    if args.no_real:
        pass
    elif (REAL / "pairs.json").exists():
        splits["real_7scenes"] = real_cases(0)
        splits["real_7scenes_moved"] = real_cases(args.real_motions)
    else:
        notes.append(f"{REAL} not found: real pairs skipped")

    results: dict[str, Any] = {"splits": {}, "per_pair": {}}
    for split, cases in splits.items():
        rows_by: dict[str, list[dict[str, Any]]] = {m: [] for m in methods}
        results["per_pair"][split] = []
        for i, case in enumerate(cases):
            case["image_png"], case["depth_png"], case["cloud_ply"] = (_png(case["image"]), _png(case["depth"]),
                                                                       _ply(case["cloud"], case.get("cloud_colors")))
            entry: dict[str, Any] = {"name": case["name"], "cloud_points": len(case["cloud"]),
                                     "overlap": None if case["overlap"] is None else round(case["overlap"], 4)}
            for mname, fn in methods.items():
                if mname == "diffreg_rgb_matching" and i2c_needs_color and case.get("cloud_colors") is None:
                    continue                                               # a colour model, a cloud without
                out = fn(case)
                err = pose_errors(out["T"], case["gt"], case["cloud"])
                row = {**err, **{k: v for k, v in out.items() if k != "T"}}
                rows_by[mname].append(row)
                entry[mname] = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}
                row.pop("timings_ms", None)
            results["per_pair"][split].append(entry)
            msg = "  ".join(f"{m}: {e['rmse']:.3f}m {e['time_s']:.2f}s" for m, e in entry.items()
                            if isinstance(e, dict) and m != "identity")
            print(f"[{split} {i + 1}/{len(cases)}] {case['name']}  {msg}", flush=True)
            for key in ("image_png", "depth_png", "cloud_ply"):
                del case[key]
        results["splits"][split] = {m: summarise(rows) for m, rows in rows_by.items() if rows}   # skipped: none
        print(split, json.dumps(results["splits"][split], indent=1), flush=True)

    results["meta"] = {
        "rigid_model": {k: models["models"][0][k] for k in ("model_name", "version")},
        "i2c_model": None if i2c_dir is None else {k: models["image_to_cloud"]["rgb"]["routes"]["matching"][k]
                                                   for k in ("model_name", "version")},
        "depth_model": None if depth_dir is None else {k: models["image_to_cloud"]["rgb"]["routes"]["depth"][k]
                                                       for k in ("model_name", "version")},
        "num_hypotheses": args.hypotheses or "server default", "ort_threads": args.threads,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "image_size": [args.width, args.height],
        "cloud_points": args.cloud_points, "max_superpoints": args.max_superpoints or "manifest",
        "synthetic_views": f"models.data.rgbd.TEST_SEEDS[{args.start}:{args.start + args.samples}]",
        "machine": machine(), "python": platform.python_version(),
        "load_average_at_end": load_average(),
        "command": "python bench/image_to_cloud.py " + " ".join(sys.argv[1:]),
        "criteria": f"recall: RMSE < {RMSE_MAX} m over the cloud points (est vs GT camera frame); inlier: pixel "
                    f"back-projected with the frame's depth within {INLIER_DIST} m of its cloud point under the GT",
        "time": "diffreg: whole in-process HTTP request (upload parsing, PNG decoding, pipeline, JSON); Open3D: "
                "back-projection + FPFH + RANSAC (+ ICP) in process, no decoding",
        "notes": notes}
    client.__exit__(None, None, None)
    write_results(results, args.out, plot)


def plot(results: dict[str, Any], path: Path) -> None:
    plt = pyplot()
    if plt is None:
        return
    methods = list(next(iter(results["splits"].values())))
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4), gridspec_kw={"width_ratios": [3, 2]})
    recall_bars(ax, results)
    ax.legend(fontsize=7, loc="lower left")
    ax.set_title("image to cloud: RMSE < 0.1 m over the cloud points")
    syn = results["per_pair"].get("synthetic_640x480", [])
    for m in methods:
        if m == "identity":
            continue
        t = sorted(e[m]["time_s"] for e in syn if m in e)
        if t:
            bx.plot(t, np.linspace(0, 1, len(t)), label=m)
    bx.axvline(1.5, color="grey", ls="--", lw=1)
    bx.set_xlabel("time per request (s), synthetic 640x480")
    bx.set_ylabel("share of requests")
    bx.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
