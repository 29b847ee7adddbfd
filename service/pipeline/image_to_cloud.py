"""ImageToCloudPipeline: the camera pose of an image in a point cloud (``mode=image_to_cloud``, issue #5).

The answer is ``T_cloud_to_camera`` (p_cam = R p_cloud + t; pixel = K p_cam / z, OpenCV convention).

With a depth map (RGB-D), no learned 2-D model is needed: the depth is a cloud in the camera frame.

    depth (H, W) -> back-project the valid pixels with K (pixel grid subsampled to <= MAX_DEPTH_POINTS)
          -> RegistrationPipeline.register(source = depth cloud, target = cloud)   (the rigid 3D-3D mode)
          -> T_camera_to_cloud, inverted -> T_cloud_to_camera
          -> its correspondences, source points replaced by their pixels: 2-D / 3-D correspondences

RGB only, route "depth" (the default when the monocular depth model, variant "mono_depth",
DIFFREG_DEPTH_MODEL_DIR, is loaded): lift the image, then register it like RGB-D

    image -> depth.onnx at about its training size (``MonoDepthModel``) -> predicted depth (h, w), K scaled
          -> pixels on depth edges dropped (``edge_mask``: a smeared boundary is a wall of flying points)
          -> back-project -> RegistrationPipeline.register(source = lifted cloud, target = cloud)
          -> ``pose.scale_icp`` (point-to-plane ICP with a scale: a monocular depth is metric only roughly)
          -> T_camera_to_cloud for the rescaled lifted cloud, inverted -> T_cloud_to_camera

RGB only, route "matching" (the learned image-to-cloud model, variant "i2c", DIFFREG_I2C_MODEL_DIR):

    image -> resized to about the model's training pixel count (K scaled with it) -> backbone.onnx once
          (image patches + cloud superpoints) -> DDIM loop with denoiser.onnx over the P x M matching matrix
          (x_T ~ the variant's noise) -> the plan x0 (P, M)
          -> pose.method "plan" (default, ``plan_pnp``): AP3P hypotheses from every patch's two heaviest
             superpoints, the most-supported few refined and scored by the whole plan, the winner
             re-associated and refined; correspondences: each patch's superpoint under that pose
          -> pose.method "ransac": mutual-max correspondences -> cv2.solvePnPRansac (EPnP) + Levenberg-Marquardt

Both paths report the same things: correspondences as rows [u, v, cloud index, confidence, reprojection
error (px)] in the uploaded image's pixels and the uploaded cloud's indices, ``num_inliers`` (rows whose
reprojection error under the answer is below ``inlier_threshold_px``) and the median reprojection error of
those inliers.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from service.errors import BadInput, ModelContractError
from service.pipeline import (DEFAULT_HYPOTHESES, ESCALATE_HYPOTHESES, Polish, Progress, RegistrationPipeline,
                              RegistrationResult, _input_index, prepare_checked)
from service.pipeline.ddim import DdimSchedule
from service.pipeline.sampler import sample
from service.pipeline.images import Intrinsics
from service.pipeline.manifest import ModelManifest
from service.pipeline.mono_depth import MonoDepthModel
from service.pipeline.hypotheses import agrees
from service.pipeline.photometric import (CHOICE_DEFAULTS, DISTINCT_DEG, DISTINCT_M, PHOTOMETRIC_DEFAULTS,
                                         SEARCH_DEFAULTS, camera_motion, choose_and_refine, keep_refined, polish)
from service.pipeline.plan_pnp import PLAN_PNP_DEFAULTS, associate, plan_pnp
from service.pipeline.pose import fitness_rmse, make_transform, rigid_inverse, scale_icp
from service.pipeline.preprocess import voxel_downsample
from service.pipeline.preprocess import CloudInputs
from service.pipeline.visibility import DepthView, slide_refine

log = logging.getLogger("diffreg")
F64 = NDArray[np.float64]

MAX_DEPTH_POINTS = 100_000     # back-projected depth pixels handed to the rigid pipeline
DEPTH_INVALID = (0, 65535)     # 0: no return; 65535: saturated / invalid in 7-Scenes and many Kinect dumps
VISIBILITY_FRAME_VOXEL = 0.05  # m: the depth frame's subsample that finds its least-constrained direction
INLIER_PX_PER_WIDTH = 0.05     # RGB-D inlier gate: 5 % of the image width (32 px at 640; one 8-px patch at 160)
# I2CModel.plans: a chain whose plan is within this of an earlier chain's (max abs, plan masses in [0, 1]) repeats it
REPEAT_TOLERANCE = 1e-4
# pose.method "plan": P3P hypotheses verified by the whole plan (plan_pnp, the default since i2c 0.2.0 is served
# with it); "ransac": the plan's mutual maxima through OpenCV's EPnP RANSAC (the route's first pose solver)
# photometric: with a coloured cloud, refine the pose so that the cloud's colours land on their pixels
# (service.pipeline.photometric; kept only where it lowers the photometric cost). ok_explained: the answer's
# status is "ok" when the kept refinement explains at least this share of the image's colour variation at the
# visible points, else "uncertain" (not calibrated into a probability; bench/i2c_photometric_probe.py)
PNP_DEFAULTS = {"method": "plan", "min_confidence": 0.05, "reprojection_px": 8.0, "ransac_iterations": 2000,
                "refine_iterations": 10, **PLAN_PNP_DEFAULTS, "photometric": True, **PHOTOMETRIC_DEFAULTS,
                **CHOICE_DEFAULTS, **SEARCH_DEFAULTS, "ok_explained": 0.7,
                "grid_shifts": [[0, 0]]}    # patch-grid offsets (model-input pixels): one backbone + plans each
PNP_METHODS = ("plan", "ransac")
BACKBONE_INPUTS = ("image", "img_pixels", "cloud_patch_feats", "cloud_point_feats", "cloud_points_c",
                   "cloud_normals_c")                                    # export/export_i2c.py's graph contract
COLOR_INPUT = "cloud_patch_colors"   # and a colour model's (fusion.cloud_color) extra backbone input
BACKBONE_OUTPUTS = ("img_feats", "cloud_feats")
DENOISER_INPUTS = ("x_t", "t", "img_feats", "cloud_feats", "img_pixels", "cloud_points_c")
NOISE_KINDS = {"gaussian": "deformable", "deformable": "deformable", "rigid": "rigid"}   # -> ddim.initial_noise
RGB_ROUTES = ("auto", "depth", "matching")
LIFT = {"coarse_scales": (1.0,),        # the lifted cloud is registered at each of these scales (best kept)
        "edge_log_jump": 0.05,          # drop a pixel whose log depth differs from a 4-neighbour's by more
        "scale_range": (0.8, 1.25),     # metric scale correction searched by scale_icp (coarse pass)
        "icp_voxel": 0.05,              # m, lifted cloud grid for scale_icp
        "icp_gates": (0.1, 0.05),       # m, coarse then fine correspondence gate
        "icp_iterations": 30}


# ------------------------------------------------------------------------------------------------- geometry

def valid_depth(depth: NDArray[np.integer]) -> NDArray[np.bool_]:
    """Pixels with a measurement (none of the DEPTH_INVALID codes): (h, w) -> (h, w) bool."""
    valid = np.ones(depth.shape, dtype=bool)
    for bad in DEPTH_INVALID:
        valid &= depth != bad
    return valid


def backproject(depth: NDArray[np.integer], k: Intrinsics, depth_scale: float,
                max_points: int = MAX_DEPTH_POINTS) -> tuple[F64, F64]:
    """Valid depth pixels -> camera-frame points (n, 3) metres and their pixels (n, 2) as (u, v).

    z = depth / depth_scale; x = (u - cx) / fx z; y = (v - cy) / fy z. When more than ``max_points`` pixels
    are valid, a regular pixel grid (every s-th row and column) keeps the subsample spread over the image."""
    valid = valid_depth(depth)
    n = int(valid.sum())
    s = max(1, math.ceil(math.sqrt(n / max_points))) if max_points > 0 else 1
    if s > 1:
        grid = np.zeros_like(valid)
        grid[::s, ::s] = True
        valid &= grid
    v, u = np.nonzero(valid)
    if len(u) > max_points:                                               # the grid's rounding: trim evenly
        keep = np.linspace(0, len(u) - 1, max_points).round().astype(np.int64)
        v, u = v[keep], u[keep]
    z = depth[v, u].astype(np.float64) / float(depth_scale)
    pts = np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], axis=1)
    return pts, np.stack([u, v], axis=1).astype(np.float64)


def edge_mask(depth: NDArray[np.floating], max_log_jump: float) -> NDArray[np.bool_]:
    """(h, w) depth -> True where no 4-neighbour's log depth differs by more than ``max_log_jump`` (a predicted
    depth map is smooth across occlusion boundaries: back-projected, those pixels are a curtain of points in
    mid air between the two surfaces)."""
    ld = np.log(np.maximum(depth, 1e-6))
    ok = np.ones(depth.shape, dtype=bool)
    dx = np.abs(np.diff(ld, axis=1)) > max_log_jump
    dy = np.abs(np.diff(ld, axis=0)) > max_log_jump
    ok[:, 1:] &= ~dx
    ok[:, :-1] &= ~dx
    ok[1:, :] &= ~dy
    ok[:-1, :] &= ~dy
    return ok


def project(t_cloud_to_camera: F64, k: Intrinsics, points: F64) -> tuple[F64, F64]:
    """Cloud points (n, 3) -> pixels (n, 2) (u, v) and camera depth z (n,)."""
    pc = np.asarray(points, np.float64) @ t_cloud_to_camera[:3, :3].T + t_cloud_to_camera[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([k.fx * pc[:, 0] / z + k.cx, k.fy * pc[:, 1] / z + k.cy], axis=1)
    return uv, z


def reprojection_errors(t_cloud_to_camera: F64, k: Intrinsics, points: F64, pixels: F64) -> F64:
    """|project(p) - pixel| in pixels, (n,); +inf for points behind (or within 1 mm of) the camera."""
    if len(points) == 0:
        return np.zeros(0)
    uv, z = project(t_cloud_to_camera, k, points)
    err = np.hypot(uv[:, 0] - pixels[:, 0], uv[:, 1] - pixels[:, 1])
    return np.where(z > 1e-3, err, np.inf)


def mutual_max(plan: NDArray[np.floating], min_confidence: float) -> F64:
    """Entries that are the maximum of their row and of their column, with mass >= min_confidence:
    (P, M) -> (K, 3) [row, col, mass], by mass, descending."""
    if plan.size == 0:
        return np.zeros((0, 3))
    j = plan.argmax(axis=1)
    i = np.arange(plan.shape[0])
    ok = plan.argmax(axis=0)[j] == i
    r, c = i[ok], j[ok]
    conf = plan[r, c].astype(np.float64)
    keep = conf >= min_confidence
    r, c, conf = r[keep], c[keep], conf[keep]
    order = np.argsort(-conf, kind="stable")
    return np.stack([r[order], c[order], conf[order]], axis=1).astype(np.float64)


def patch_grid(width: int, height: int, stride: int) -> NDArray[np.float32]:
    """Centre pixels (u, v) of the stride x stride patches, row-major: -> (P, 2) float32 (the order of the
    image backbone's flattened stride-s feature map; same rule as models.data.i2c_dataset.patch_grid)."""
    rows, cols = np.mgrid[0:height // stride, 0:width // stride]
    uv = np.stack([cols.ravel(), rows.ravel()], axis=1) * stride + (stride - 1) / 2.0
    return uv.astype(np.float32)


def _cv2() -> Any:
    try:
        import cv2
    except ImportError:
        return None
    cv2.setNumThreads(1)
    return cv2


PNP_SOLVERS = ("epnp", "ap3p", "sqpnp")   # RANSAC's minimal solver in solve_pnp (the service uses epnp)


def solve_pnp(pixels: F64, points: F64, k: Intrinsics, threshold_px: float, iterations: int, seed: int,
              solver: str = "epnp") -> tuple[F64 | None, NDArray[np.bool_]]:
    """PnP + RANSAC (cv2.solvePnPRansac, ``solver`` hypotheses: one of PNP_SOLVERS), then Levenberg-Marquardt
    on the inliers: pixels (n, 2), points (n, 3) -> (T_cloud_to_camera or None, inlier mask (n,))."""
    if solver not in PNP_SOLVERS:
        raise ValueError(f"solver {solver!r}: one of {PNP_SOLVERS}")
    cv2 = _cv2()
    n = len(points)
    none = (None, np.zeros(n, dtype=bool))
    if cv2 is None or n < 6:
        return none
    obj = np.ascontiguousarray(points, np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(pixels, np.float64).reshape(-1, 1, 2)
    kk = k.matrix()
    cv2.setRNGSeed(int(seed) % (2 ** 31))                                # same request, same answer
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, kk, None, iterationsCount=int(iterations),
                                                 reprojectionError=float(threshold_px), confidence=0.9999,
                                                 flags=getattr(cv2, f"SOLVEPNP_{solver.upper()}"))
    except cv2.error as e:
        log.info(f"solvePnPRansac failed: {e}")
        return none
    if not ok or inl is None or len(inl) < 6:
        return none
    idx = inl.ravel()
    try:
        rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], kk, None, rvec, tvec)
    except cv2.error:
        pass
    r, _ = cv2.Rodrigues(rvec)
    t = make_transform(r, tvec.ravel())
    mask = reprojection_errors(t, k, points, pixels) < threshold_px
    return t, mask


# ------------------------------------------------------------------------------------------------- results

@dataclass
class ImageToCloudResult:
    transformation: F64                  # (4, 4) T_cloud_to_camera, p_cam = R p_cloud + t
    used_depth: bool
    registered: bool                     # False: no pose found (RGB-only PnP without enough inliers)
    correspondences: F64                 # (K, 5) [u, v, cloud index, confidence, reprojection error px]
    num_inliers: int
    inlier_threshold_px: float
    reprojection_error_px: float | None  # median over the inliers
    num_steps: int
    seed: int
    num_superpoints: dict[str, int]
    num_depth_points: int                # back-projected pixels registered (0 without depth)
    image_size: tuple[int, int]          # (width, height) of the uploaded image
    intrinsics: Intrinsics
    model: dict[str, str]                # the model that answered (rigid for RGB-D, i2c / depth for RGB only)
    route: str = "rgbd"                  # rgbd | depth (lifted RGB only) | matching (2-D / 3-D matches + PnP)
    depth_scale_correction: float | None = None   # route depth: factor applied to the predicted depth
    photometric_refinement: dict[str, Any] | None = None   # route matching with colours: what the refinement did
    num_chains: int | None = None        # route matching: DDIM chains solved (fewer than asked when one repeated)
    visibility_shift_m: float | None = None  # RGB-D: how far the depth-frame check moved the camera (0: kept)
    fitness: float | None = None         # RGB-D: of the depth cloud on the cloud (rigid mode's semantics)
    inlier_rmse: float | None = None
    status: str | None = None            # RGB-D: the rigid calibration's; RGB only: "failed" without a pose
    confidence: float | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    trust_reasons: list[dict[str, Any]] = field(default_factory=list)   # RGB-D: the rigid answer's


def _visibility_polish(view: DepthView, pts: F64, cloud: F64, slid: list[float]) -> Polish:
    """The rigid pipeline's ``polish`` hook for an RGB-D request (source = depth frame, target = cloud): the
    answer checked against the camera's view (``visibility.slide_refine``); each shift taken is appended to
    ``slid``."""
    frame = voxel_downsample(pts, VISIBILITY_FRAME_VOXEL).astype(np.float64)

    def polish(t_cam_to_cloud: F64, icp: Callable[[F64], F64]) -> F64:
        t, moved = slide_refine(view, frame, cloud, rigid_inverse(t_cam_to_cloud),
                                lambda t_c2cam: rigid_inverse(icp(rigid_inverse(t_c2cam))))
        slid.append(moved)
        return rigid_inverse(t)
    return polish


def _model_ref(manifest: ModelManifest) -> dict[str, str]:
    return {"name": manifest.model_name, "version": manifest.version}


def _finish(t: F64, k: Intrinsics, pixels: F64, cloud_idx: NDArray[np.int64], conf: F64, cloud: F64,
            threshold: float) -> tuple[F64, int, float | None]:
    """Rows [u, v, index, confidence, error], the inlier count and the inliers' median error."""
    err = reprojection_errors(t, k, cloud[cloud_idx], pixels) if len(cloud_idx) else np.zeros(0)
    inl = err < threshold
    rows = np.concatenate([pixels, cloud_idx[:, None].astype(np.float64), conf[:, None],
                           np.where(np.isfinite(err), err, -1.0)[:, None]], axis=1) if len(cloud_idx) \
        else np.zeros((0, 5))
    return rows, int(inl.sum()), float(np.median(err[inl])) if inl.any() else None


def matching_status(registered: bool, photometric: dict[str, Any] | None, ok_explained: float) -> str:
    """Route matching's status: failed without a pose; ok when the photometric refinement was kept and the
    cloud's colours explain at least ``ok_explained`` of the image's colour variation where the pose sees the
    cloud; else uncertain (no colours, or they do not agree)."""
    if not registered:
        return "failed"
    if photometric and photometric.get("kept") and (photometric.get("explained") or -1.0) >= ok_explained:
        return "ok"
    return "uncertain"


@dataclass
class MatchingPlans:
    """Route matching's plans and what they refer to."""

    plans: list[NDArray[np.float32]]     # (P, M) final x0 of each DDIM chain (of every grid shift)
    num_steps: int
    cloud_inputs: CloudInputs            # of the re-centred cloud
    centre: F64                          # (3,) what was subtracted from the uploaded cloud
    plan_pixels: list[F64]               # each plan's (P, 2) patch centres (its grid's), uploaded image's pixels
    threshold_px: float                  # pose.reprojection_px in the uploaded image's pixels

    @property
    def pixels(self) -> F64:
        """The first (unshifted) grid's patch centres: those of plans[0]."""
        return self.plan_pixels[0]


# ------------------------------------------------------------------------------------------------- i2c model

def grid_shifts(shifts: Any, stride: int) -> list[tuple[float, float]]:
    """The manifest's ``pose.grid_shifts``, checked: a non-empty list of [dx, dy] patch-grid offsets in
    model-input pixels, each at most the stride (a larger offset is another patch's grid)."""
    def number(v: Any) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and abs(v) <= stride

    if not (isinstance(shifts, list) and shifts
            and all(isinstance(d, (list, tuple)) and len(d) == 2 and all(map(number, d)) for d in shifts)):
        raise ModelContractError(f"i2c manifest: pose.grid_shifts {shifts!r}: a non-empty list of [dx, dy] offsets "
                                 f"of at most the stride ({stride}) in model-input pixels")
    return [(float(a), float(b)) for a, b in shifts]


class I2CModel:
    """The learned RGB-only model (variant "i2c"): manifest + two contract-checked graphs."""

    def __init__(self, manifest: ModelManifest, threads: int) -> None:
        self.manifest = manifest.require_variant("i2c")
        self.config = manifest.config
        self.backbone = manifest.open_graph("backbone", threads)
        self.denoiser = manifest.open_graph("denoiser", threads)
        self.needs_color = bool(self.config.get("fusion", {}).get("cloud_color", False))
        want_bb = BACKBONE_INPUTS + ((COLOR_INPUT,) if self.needs_color else ())
        for graph, want in ((self.backbone, want_bb), (self.denoiser, DENOISER_INPUTS)):
            got = [v.name for v in graph.session.get_inputs()]
            if sorted(got) != sorted(want):
                raise ModelContractError(f"{graph.name}: inputs {got}; the image-to-cloud pipeline feeds {list(want)}")
        outs = set(self.backbone.output_names)
        if not set(BACKBONE_OUTPUTS) <= outs or "x0_pred" not in self.denoiser.output_names:
            raise ModelContractError(f"i2c graphs: outputs {sorted(outs)} / {self.denoiser.output_names}; need "
                                     f"{list(BACKBONE_OUTPUTS)} and x0_pred")
        im = self.config.get("image", {})
        self.stride = int(im.get("stride", 8))
        self.train_size = (int(im.get("width", 160)), int(im.get("height", 120)))
        noise = self.config.get("matching", {}).get("noise", "gaussian")
        if noise not in NOISE_KINDS:
            raise ModelContractError(f"i2c manifest: unknown matching.noise {noise!r}")
        self.noise = NOISE_KINDS[noise]
        self.pose_cfg = {**PNP_DEFAULTS, **self.config.get("pose", {})}
        if self.pose_cfg["method"] not in PNP_METHODS:
            raise ModelContractError(f"i2c manifest: pose.method {self.pose_cfg['method']!r}, not one of {PNP_METHODS}")
        grid_shifts(self.pose_cfg["grid_shifts"], self.stride)            # a bad one fails at load, not per request

    @classmethod
    def load(cls, model_dir: Path | str, threads: int = 2) -> "I2CModel":
        return cls(ModelManifest.load(Path(model_dir)), threads)

    def input_size(self, width: int, height: int) -> tuple[int, int]:
        """The size the image is resized to: about the training pixel count, aspect kept, multiples of the
        stride (at least 2 patches per side)."""
        tw, th = self.train_size
        s = math.sqrt(tw * th / float(width * height))
        st = self.stride
        return (max(2 * st, int(round(width * s / st)) * st), max(2 * st, int(round(height * s / st)) * st))

    def plans(self, image01: NDArray[np.float32], pixels: NDArray[np.float32], ci: CloudInputs,
              num_steps: int | None, seed: int, num_hypotheses: int, tick: Progress
              ) -> tuple[list[NDArray[np.float32]], int, dict[str, float]]:
        """Backbone once, then up to ``num_hypotheses`` DDIM chains: -> final x0_pred (P, M) of each, S, timings.

        The chains stop at the first one whose plan repeats an earlier chain's (max |difference| <
        ``REPEAT_TOLERANCE``): the denoiser is then not reading x_T, so further chains would only repeat it.
        That is what the served i2c model does at its S = 1: the chain is one x0 prediction from x_T at
        t = 999 (alpha_bar 2e-9: pure noise), and on development views the chains' plans differed by
        < 1e-6. Solving the same plan again only cost time (two of the three PnP runs of route matching)."""
        ms: dict[str, float] = {}
        tick("backbone", 0, 1)
        t0 = time.perf_counter()
        color = {COLOR_INPUT: ci.patch_colors} if self.needs_color else {}
        bb = self.backbone.run(image=image01.transpose(2, 0, 1)[None], img_pixels=pixels,
                               cloud_patch_feats=ci.patch_feats, cloud_point_feats=ci.point_feats,
                               cloud_points_c=ci.points_c, cloud_normals_c=ci.normals_c, **color)
        ms["backbone"] = round((time.perf_counter() - t0) * 1000.0, 2)
        schedule = DdimSchedule.from_manifest(self.manifest.data["schedule"], num_steps)
        feats = {"img_feats": bb["img_feats"], "cloud_feats": bb["cloud_feats"], "img_pixels": pixels,
                 "cloud_points_c": ci.points_c}
        shape = (len(pixels), len(ci.points_c))
        total = num_hypotheses * schedule.num_steps
        out = []
        t0 = time.perf_counter()
        for k in range(num_hypotheses):
            tick("denoise", k * schedule.num_steps, total)
            res = sample(self.denoiser, schedule, feats, shape, np.random.default_rng([seed, k]), 1.0,
                         lambda i, n, k=k: tick("denoise", k * n + i, total), noise=self.noise)
            if any(float(np.abs(res.x0_pred - q).max()) < REPEAT_TOLERANCE for q in out):
                break
            out.append(res.x0_pred)
        ms["denoise"] = round((time.perf_counter() - t0) * 1000.0, 2)
        return out, schedule.num_steps, ms

    def info(self) -> dict[str, Any]:
        return self.manifest.info()


# ------------------------------------------------------------------------------------------------- pipeline

class ImageToCloudPipeline:
    """RGB-D through the loaded rigid pipeline (always available); RGB only through a ``MonoDepthModel`` (route
    "depth": lift, then the rigid pipeline) and / or an ``I2CModel`` (route "matching")."""

    def __init__(self, rigid: RegistrationPipeline, i2c: I2CModel | None = None,
                 mono: MonoDepthModel | None = None) -> None:
        self.rigid = rigid
        self.i2c = i2c
        self.mono = mono
        # RGB-D: check the answer against the camera's own view (service.pipeline.visibility). Off: on held-out
        # views it lost more answers than it rescued (bench/rgbd_visibility.py: +3 / -4 and +0 / -2 of 120)
        self.visibility = False
        # RGB-D: let the rigid pipeline's second look (its DIFFREG_SECOND_LOOK setting) run on the depth frame too.
        # Off: see bench/rgbd_second_look.py and the README (Image-to-cloud mode)
        self.second_look = False
        rgb = mono if mono is not None else i2c
        self.manifest = rigid.manifest if rgb is None else rgb.manifest   # what /models shows for the mode

    @classmethod
    def load(cls, rigid: RegistrationPipeline, i2c_dir: Path | str | None, threads: int = 2,
             depth_dir: Path | str | None = None) -> "ImageToCloudPipeline":
        """A folder without a manifest.json (or None) disables its RGB-only route; a present but broken model
        raises ModelContractError (the service must not become ready)."""
        def present(d: Path | str | None) -> bool:
            return d is not None and (Path(d) / "manifest.json").is_file()
        i2c = None
        if present(i2c_dir):
            if _cv2() is None:
                raise ModelContractError(f"{i2c_dir}: the image-to-cloud model needs OpenCV (pip install "
                                         "opencv-python-headless) for PnP")
            i2c = I2CModel.load(i2c_dir, threads)  # type: ignore[arg-type]
        mono = MonoDepthModel.load(depth_dir, threads) if present(depth_dir) else None  # type: ignore[arg-type]
        return cls(rigid, i2c, mono)

    @property
    def rgb_available(self) -> bool:
        return self.i2c is not None or self.mono is not None

    def rgb_routes(self) -> list[str]:
        """The RGB-only routes this server can take, the default first."""
        return [r for r, m in (("depth", self.mono), ("matching", self.i2c)) if m is not None]

    def register(self, image: NDArray[np.uint8], cloud: NDArray[np.floating], intrinsics: Intrinsics,
                 depth: NDArray[np.integer] | None = None, depth_scale: float = 1000.0, *,
                 num_steps: int | None = None, seed: int = 0, num_hypotheses: int = DEFAULT_HYPOTHESES,
                 refine: bool = True, voxel_size: float | None = None,
                 progress: Progress | None = None, escalate_to: int | None = ESCALATE_HYPOTHESES,
                 rgb_route: str = "auto", cloud_colors: NDArray[np.floating] | None = None) -> ImageToCloudResult:
        """image (H, W, 3) uint8, cloud (n, 3) metres, intrinsics of the image, optional depth (H, W) registered
        to the image (value / depth_scale = metres) -> ImageToCloudResult (T_cloud_to_camera). Without depth,
        ``rgb_route`` picks the RGB-only route: auto (the first of ``rgb_routes()``), depth or matching.
        ``cloud_colors`` (n, 3) RGB in [0, 1]: the cloud's colours, which a colour i2c model (route matching)
        needs; the other routes ignore them."""
        tick: Progress = progress or (lambda stage, done, total: None)
        cloud64 = np.asarray(cloud, np.float64)
        if depth is not None:
            return self._rgbd(image, cloud64, intrinsics, depth, depth_scale, num_steps, seed, num_hypotheses,
                              refine, voxel_size, tick, escalate_to)
        routes = self.rgb_routes()
        if not routes:
            raise BadInput("this server registers images to clouds only with a depth map: send the 'depth' field "
                           "(16-bit PNG registered to the image); it has no RGB-only image-to-cloud model "
                           "(DIFFREG_DEPTH_MODEL_DIR, DIFFREG_I2C_MODEL_DIR)", field="depth")
        if rgb_route not in RGB_ROUTES:
            raise BadInput(f"rgb_route {rgb_route!r}: one of {list(RGB_ROUTES)}", field="rgb_route")
        route = routes[0] if rgb_route == "auto" else rgb_route
        if route not in routes:
            raise BadInput(f"rgb_route {route!r} is not available on this server (available: {routes})",
                           field="rgb_route")
        if route == "depth":
            return self._rgb_lifted(image, cloud64, intrinsics, num_steps, seed, num_hypotheses, refine, voxel_size,
                                    tick, escalate_to)
        return self._rgb(image, cloud64, intrinsics, num_steps, seed, num_hypotheses, tick, cloud_colors)

    # ---------------------------------------------------------------------------------------------- RGB-D
    def _rgbd(self, image: NDArray[np.uint8], cloud: F64, k: Intrinsics, depth: NDArray[np.integer],
              depth_scale: float, num_steps: int | None, seed: int, num_hypotheses: int, refine: bool,
              voxel_size: float | None, tick: Progress, escalate_to: int | None) -> ImageToCloudResult:
        tick("backproject", 0, 1)
        t0 = time.perf_counter()
        pts, pix = backproject(depth, k, depth_scale)
        ms = {"backproject": round((time.perf_counter() - t0) * 1000.0, 2)}
        if len(pts) < 3:
            raise BadInput(f"depth: only {len(pts)} valid pixels", field="depth")
        view = None
        if self.visibility:
            view = DepthView(np.where(valid_depth(depth), depth / float(depth_scale), 0.0), k)
        return self._lifted_register(image, cloud, k, pts, pix, num_steps, seed, num_hypotheses, refine, voxel_size,
                                     tick, escalate_to, ms, t0, None, view)

    def _lifted_register(self, image: NDArray[np.uint8], cloud: F64, k: Intrinsics, pts: F64, pix: F64,
                         num_steps: int | None, seed: int, num_hypotheses: int, refine: bool,
                         voxel_size: float | None, tick: Progress, escalate_to: int | None, ms: dict[str, float],
                         t0: float, mono: MonoDepthModel | None, view: DepthView | None = None
                         ) -> ImageToCloudResult:
        """Camera-frame points ``pts`` (n, 3) seen at ``pix`` (n, 2) (uploaded image pixels) -> the rigid
        registration onto the cloud -> the result. ``mono``: the points are a predicted depth (route "depth"):
        their scale is corrected by ``pose.scale_icp`` after the registration. ``view``: the measured depth
        frame; the rigid answer is then checked against it (``visibility.slide_refine``) before its status."""
        h, w = image.shape[:2]
        coarse = tuple(LIFT["coarse_scales"]) if mono is not None else (1.0,)
        slid: list[float] = []                 # the visibility check's shift, per rigid answer it checked
        polish = None if view is None else _visibility_polish(view, pts, cloud, slid)

        def register(c: float) -> RegistrationResult:
            try:
                return self.rigid.register(pts * c, cloud, num_steps=num_steps, seed=seed, voxel_size=voxel_size,
                                           refine=refine, num_hypotheses=num_hypotheses, progress=tick,
                                           escalate_to=escalate_to if len(coarse) == 1 else None, polish=polish,
                                           second_look=self.second_look and mono is None)
            except BadInput as e:                                          # name the upload it came from
                if e.field == "source":
                    what, fld = ("depth (back-projected):", "depth") if mono is None else \
                        ("image (its predicted depth, back-projected):", "image")
                    raise BadInput(e.detail.replace("source:", what, 1), field=fld) from None
                if e.field == "target":
                    raise BadInput(e.detail.replace("target:", "cloud:", 1), field="cloud") from None
                raise
        # a monocular scale can be off by tens of percent, more than the rigid model's metric features forgive:
        # try each coarse scale, keep the answer the rigid calibration trusts most (fitness without one)
        tried = [(c, register(c)) for c in coarse]
        c0, r = max(tried, key=lambda cr: (cr[1].confidence if cr[1].confidence is not None else cr[1].fitness))
        t1 = time.perf_counter()
        t_cam2c, scale = r.transformation, None
        fitness, rmse = r.fitness, r.inlier_rmse
        if mono is not None:
            tick("scale", 0, 1)
            cfg = LIFT
            ref = voxel_downsample(cloud, float(r.voxel_size)).astype(np.float64)
            tree = cKDTree(ref)
            src = voxel_downsample(pts * c0, float(cfg["icp_voxel"])).astype(np.float64)
            lo, hi = cfg["scale_range"]
            g0, g1 = cfg["icp_gates"]
            s0, t_cam2c = scale_icp(src, tree, ref, t_cam2c, g0, cfg["icp_iterations"], scale_range=(lo, hi))
            s1, t_cam2c = scale_icp(src * s0, tree, ref, t_cam2c, g1, cfg["icp_iterations"],
                                    scale_range=(0.9, 1.1))
            scale = c0 * s0 * s1
            # the rigid answer's fitness was of the unscaled cloud: re-measure the rescaled one as the rigid mode
            # does (both clouds on its fine grid, within 2 x voxel_size), on the tree built above
            vs = float(r.voxel_size)
            fitness, rmse = fitness_rmse(voxel_downsample(pts * scale, vs).astype(np.float64), tree, t_cam2c, 2.0 * vs)
            ms["scale"] = round((time.perf_counter() - t1) * 1000.0, 2)
            t1 = time.perf_counter()
        t_c2cam = np.linalg.inv(t_cam2c)
        t_c2cam[3] = [0.0, 0.0, 0.0, 1.0]
        corr = r.correspondences
        si, ci = corr[:, 0].astype(np.int64), corr[:, 1].astype(np.int64)
        thr = INLIER_PX_PER_WIDTH * w
        rows, n_in, med = _finish(t_c2cam, k, pix[si], ci, corr[:, 2], cloud, thr)
        ms.update({key: v for key, v in r.timings_ms.items() if key != "total"})
        ms["correspondences"] = round((time.perf_counter() - t1) * 1000.0, 2)
        ms["total"] = round((time.perf_counter() - t0) * 1000.0, 2)     # wall time ("chains" overlap)
        return ImageToCloudResult(
            transformation=t_c2cam, used_depth=mono is None, registered=True, correspondences=rows,
            num_inliers=n_in, inlier_threshold_px=thr, reprojection_error_px=med, num_steps=r.num_steps, seed=seed,
            num_superpoints={"depth": r.num_superpoints["source"], "cloud": r.num_superpoints["target"]},
            num_depth_points=len(pts), image_size=(w, h), intrinsics=k,
            model=_model_ref(self.rigid.manifest if mono is None else mono.manifest),
            fitness=fitness, inlier_rmse=rmse, status=r.status, confidence=r.confidence,
            trust_reasons=r.trust_reasons, timings_ms=ms, route="rgbd" if mono is None else "depth",
            depth_scale_correction=scale, visibility_shift_m=slid[-1] if slid else None)

    # ---------------------------------------------------------------------------------------------- RGB lifted
    def _rgb_lifted(self, image: NDArray[np.uint8], cloud: F64, k: Intrinsics, num_steps: int | None, seed: int,
                    num_hypotheses: int, refine: bool, voxel_size: float | None, tick: Progress,
                    escalate_to: int | None) -> ImageToCloudResult:
        m = self.mono
        assert m is not None
        h, w = image.shape[:2]
        tick("depth", 0, 1)
        t0 = time.perf_counter()
        depth, ks, net_ms = m.predict(image, k)
        keep = edge_mask(depth, float(LIFT["edge_log_jump"]))
        pts, pix_s = backproject(np.where(keep, depth, 0.0), ks, 1.0)
        sx, sy = depth.shape[1] / w, depth.shape[0] / h
        pix = np.stack([(pix_s[:, 0] + 0.5) / sx - 0.5, (pix_s[:, 1] + 0.5) / sy - 0.5], axis=1)
        ms = {"depth_net": round(net_ms, 2), "depth": round((time.perf_counter() - t0) * 1000.0, 2)}
        if len(pts) < 3:
            raise BadInput("image: the predicted depth has fewer than 3 usable pixels", field="image")
        return self._lifted_register(image, cloud, k, pts, pix, num_steps, seed, num_hypotheses, refine, voxel_size,
                                     tick, escalate_to, ms, t0, m)

    # ---------------------------------------------------------------------------------------------- RGB only
    def matching_plans(self, image: NDArray[np.uint8], cloud: F64, colors: NDArray[np.floating] | None,
                       num_steps: int | None, seed: int, num_hypotheses: int, tick: Progress,
                       ms: dict[str, float]) -> "MatchingPlans":
        """Route matching up to its plans: the cloud re-centred and prepared, the image resized to the model's
        input, the backbone once and ``num_hypotheses`` DDIM chains (timings into ``ms``)."""
        from PIL import Image

        m = self.i2c
        assert m is not None
        h, w = image.shape[:2]
        tick("preprocess", 0, 1)
        t0 = time.perf_counter()
        c = cloud.mean(0)                                                  # re-centre before float32 work
        ci = prepare_checked(cloud - c, m.config["preprocess"], "cloud", colors if m.needs_color else None)
        iw, ih = m.input_size(w, h)
        sx, sy = iw / w, ih / h
        pix_small = patch_grid(iw, ih, m.stride)
        shifts = grid_shifts(m.pose_cfg["grid_shifts"], m.stride)        # pose_cfg may be changed after load
        pad = int(math.ceil(max(max(abs(a) / sx, abs(b) / sy) for a, b in shifts)))
        src = Image.fromarray(np.pad(image, ((pad, pad), (pad, pad), (0, 0)), mode="edge") if pad else image)
        ms["preprocess"] = round((time.perf_counter() - t0) * 1000.0, 2)
        thr = float(m.pose_cfg["reprojection_px"]) / sx                   # one training-size patch, in our pixels
        plans: list[NDArray[np.float32]] = []
        plan_pixels: list[F64] = []
        steps = 0
        for dx, dy in shifts:                          # the same image under a patch grid offset by (dx, dy)
            ox, oy = dx / sx, dy / sy                  # the offset in uploaded-image pixels
            if (iw, ih) == (w, h) and ox == oy == 0.0:
                small = image
            else:
                box = (pad + ox, pad + oy, pad + ox + w, pad + oy + h)
                small = np.asarray(src.resize((iw, ih), Image.Resampling.BILINEAR, box=box), dtype=np.uint8)
            got, steps, t_ms = m.plans(small.astype(np.float32) / 255.0, pix_small, ci, num_steps, seed,
                                       num_hypotheses, tick)
            for key, v in t_ms.items():
                ms[key] = round(ms.get(key, 0.0) + v, 2)
            pix = np.stack([(pix_small[:, 0] + 0.5) / sx - 0.5 + ox, (pix_small[:, 1] + 0.5) / sy - 0.5 + oy], 1)
            plans += got
            plan_pixels += [pix] * len(got)
        return MatchingPlans(plans, steps, ci, c, plan_pixels, thr)

    def _rgb(self, image: NDArray[np.uint8], cloud: F64, k: Intrinsics, num_steps: int | None, seed: int,
             num_hypotheses: int, tick: Progress, colors: NDArray[np.floating] | None = None) -> ImageToCloudResult:
        m = self.i2c
        assert m is not None
        if m.needs_color and colors is None:
            raise BadInput("cloud: the RGB-only model of this server (route matching) matches colours, and this "
                           "cloud has none: send a PLY with red, green and blue vertex properties, or the depth "
                           "map too", field="cloud")
        h, w = image.shape[:2]
        ms: dict[str, float] = {}
        k_hyp = max(1, int(num_hypotheses))
        mp = self.matching_plans(image, cloud, colors, num_steps, seed, k_hyp, tick, ms)
        ci, c, thr = mp.cloud_inputs, mp.centre, mp.threshold_px
        tick("pose", 0, len(mp.plans))
        t0 = time.perf_counter()
        cfg = m.pose_cfg
        sp = ci.points_c.astype(np.float64)                                # centred cloud frame
        best: tuple[float, F64 | None, F64] = (-1.0, None, np.zeros((0, 3)))
        cv2 = _cv2() if cfg["method"] == "plan" else None
        hyps: list[F64] = []                                               # every chain's refined hypotheses
        hyp_support: list[F64] = []                                        # and their plan support
        best_plan, pix_full = mp.plans[0], mp.plan_pixels[0]               # the best chain's plan and grid
        for kk, (plan, pix) in enumerate(zip(mp.plans, mp.plan_pixels)):
            tick("pose", kk, len(mp.plans))
            if cv2 is not None:                                            # method "plan"
                pp = plan_pnp(plan, pix, sp, k.matrix(), thr, seed + kk, cv2,
                              **{key: cfg[key] for key in PLAN_PNP_DEFAULTS})
                t_c, corr, score = pp.transformation, pp.correspondences, pp.score
                if t_c is None:
                    corr = mutual_max(plan, float(cfg["min_confidence"]))
                elif pp.refined is not None:
                    hyps.append(pp.refined)
                    hyp_support.append(np.asarray(pp.refined_scores, np.float64))
            else:                                                          # method "ransac" (or no OpenCV)
                corr = mutual_max(plan, float(cfg["min_confidence"]))
                i, j = corr[:, 0].astype(np.int64), corr[:, 1].astype(np.int64)
                t_c, mask = solve_pnp(pix[i], sp[j], k, thr, int(cfg["ransac_iterations"]), seed + kk)
                score = float(mask.sum())
            score = score if t_c is not None else 0.0
            if score > best[0]:
                best, best_plan, pix_full = (score, t_c, corr), plan, pix
        _, t_c, corr = best
        registered = t_c is not None
        photo: dict[str, Any] | None = None
        cv2p = _cv2() if registered and colors is not None and cfg["photometric"] else None
        if cv2p is not None:
            t1 = time.perf_counter()
            poses = np.concatenate([t_c[None]] + hyps)                     # the PnP's pick first
            img01, pts_c, col = image.astype(np.float32) / 255.0, cloud - c, np.asarray(colors, np.float64)
            rounds = int(cfg["photometric_search_rounds"])
            support = np.concatenate([[best[0]]] + hyp_support) if cv2 is not None else None   # aligned with poses
            ch = choose_and_refine(poses, img01, k.matrix(), pts_c, col, cv2p, seed=seed, refine_fully=rounds <= 0,
                                   support=support,
                                   **{key: cfg[key] for key in CHOICE_DEFAULTS},
                                   **{key: cfg[key] for key in PHOTOMETRIC_DEFAULTS})
            pr = ch.refinement
            if rounds > 0:                                                # the search around the answer
                pr = polish(pr, ch.start, img01, k.matrix(), pts_c, col, cv2p, seed=seed,
                            photometric_search_rounds=rounds, reference=ch.hypothesis,
                            search={key: cfg[key] for key in ("photometric_score_points", "photometric_score_width",
                                                              *SEARCH_DEFAULTS) if key != "photometric_search_rounds"},
                            photometric_quick_points=int(cfg["photometric_quick_points"]),
                            photometric_quick_widths=list(cfg["photometric_quick_widths"]),
                            **{key: cfg[key] for key in PHOTOMETRIC_DEFAULTS})
            kept = keep_refined(pr)
            t_c = pr.transformation if kept else ch.start
            moved, turned = camera_motion(ch.hypothesis, t_c)
            photo = {"kept": kept, "cost_before": pr.cost_before, "cost_after": pr.cost_after,
                     "explained": pr.explained if kept else None, "visible_points": pr.visible,
                     "moved": moved, "turned_deg": turned, "hypotheses_scored": ch.scored,
                     "candidates_refined": ch.refined, "chosen_rank": ch.chosen_rank,
                     "changed_hypothesis": not agrees(poses[0], ch.hypothesis, DISTINCT_DEG, DISTINCT_M),
                     "search_rounds": max(0, rounds), "search_improved": kept and pr.search_improved}
            if photo["changed_hypothesis"] or kept:                       # the answer's own correspondences
                corr = associate(best_plan, t_c, pix_full, sp, k.matrix(), thr, int(cfg["score_top"]),
                                 float(cfg["sigma_frac"]))
            ms["photometric"] = round((time.perf_counter() - t1) * 1000.0, 2)
        t_c2cam = t_c @ make_transform(np.eye(3), -c) if t_c is not None else np.eye(4)   # un-centre the cloud
        cloud_idx = _input_index(ci, corr[:, 1], cKDTree(ci.points_f))     # superpoint -> an uploaded point
        rows, n_in, med = _finish(t_c2cam, k, pix_full[corr[:, 0].astype(np.int64)], cloud_idx, corr[:, 2],
                                  cloud, thr)
        if not registered:
            n_in, med = 0, None
        ms["pose"] = round((time.perf_counter() - t0) * 1000.0 - ms.get("photometric", 0.0), 2)
        ms["total"] = round(sum(ms.values()), 2)
        return ImageToCloudResult(
            transformation=t_c2cam, used_depth=False, registered=registered, correspondences=rows,
            num_inliers=n_in, inlier_threshold_px=thr, reprojection_error_px=med, num_steps=mp.num_steps,
            seed=seed, num_superpoints={"patches": len(pix_full), "cloud": len(ci.points_c)}, num_depth_points=0,
            image_size=(w, h), intrinsics=k, model=_model_ref(m.manifest),
            status=matching_status(registered, photo, float(cfg["ok_explained"])), timings_ms=ms, route="matching",
            photometric_refinement=photo, num_chains=len(mp.plans))

    def info(self) -> dict[str, Any]:
        """What /models and /readyz say about the mode."""
        routes = self.rgb_routes()
        models = {"depth": self.mono, "matching": self.i2c}
        return {"rgbd": {"available": True, "model": _model_ref(self.rigid.manifest)},
                "rgb": {"available": bool(routes), "routes": routes,
                        "model": _model_ref(models[routes[0]].manifest) if routes else None,   # type: ignore[union-attr]
                        "route_models": {r: _model_ref(models[r].manifest) for r in routes}}}   # type: ignore[union-attr]
