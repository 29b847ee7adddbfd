"""Image-to-cloud (2D-3D) training samples from the procedural RGB-D generator (``models.data.rgbd``).

One sample = one query RGB image + the fused cloud of its room, with the camera pose ``T_cloud_to_camera``.
Generating and preprocessing a sample costs about half a second, a training step a fraction of that, so
``build_cache`` writes each sample once (``cache/i2c-train/sample_<seed>.npz``, reproducible from the seed
and the config, deleted freely) and ``I2CSampler`` draws from the cache with fresh augmentation:

    image   colour jitter (brightness, contrast, saturation, per-channel gain, gamma) and pixel noise;
            no flips, crops or resizes, which would change K
    cloud   a random SO(3) rotation and translation of the cloud frame. The point backbone's inputs are
            rotation invariant (``service.pipeline.preprocess.patch_features``), so only the superpoint
            coordinates and normals move, exactly as if the cloud had been preprocessed in the new frame;
            the GT pose becomes T_cloud_to_camera @ inv(A)

GT patch <-> superpoint matches (E_0 of the paper): every stride x stride image patch is back-projected at
its centre pixel with the median valid GT depth of its central window, moved into the cloud frame with
inv(T_cloud_to_camera), and matched to the superpoints by mutual nearest neighbour within ``radius``.
This is one-to-one (2D3D-MATR / official Diff-Reg 2D-3D use a many-to-many radius search); one-to-one
suits the Sinkhorn plan with dustbins, whose rows and columns each carry at most unit mass.
"""
from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from models.data.dataset import run_jobs, save_npz
from models.data.rgbd import make_rgbd_sample
from models.data.synthetic import random_rotation
from service.pipeline.preprocess import CloudInputs, mutual_nn_matches, prepare_cloud

METRIC_POINTS = 4096   # cloud points kept per sample for the registration RMSE (official: all input points)


def patch_grid(width: int, height: int, stride: int) -> np.ndarray:
    """Centre pixels (u, v) of the stride x stride patches, row-major: -> (P, 2) float32, P = (H/s)(W/s).

    Integer pixel centres (OpenCV): the patch covering pixels [s c, s c + s) has centre s c + (s - 1) / 2.
    The image backbone's stride-s feature map is flattened in the same row-major order.
    """
    if width % stride or height % stride:
        raise ValueError(f"image size {width}x{height} must be a multiple of the stride {stride}")
    rows, cols = np.mgrid[0:height // stride, 0:width // stride]
    uv = np.stack([cols.ravel(), rows.ravel()], axis=1) * stride + (stride - 1) / 2.0
    return uv.astype(np.float32)


def patch_points(depth_mm: np.ndarray, K: np.ndarray, stride: int) -> np.ndarray:
    """GT 3-D point of every patch in the camera frame: depth (H, W) uint16 mm -> (P, 3) float64, NaN if the
    patch's central (stride/2)^2 window has no valid depth."""
    h, w = depth_mm.shape
    uv = patch_grid(w, h, stride).astype(np.float64)                       # (P, 2)
    lo, hi = stride // 4, stride - stride // 4
    win = depth_mm.reshape(h // stride, stride, w // stride, stride)[:, lo:hi, :, lo:hi]
    win = win.transpose(0, 2, 1, 3).reshape(-1, (hi - lo) ** 2).astype(np.float64)  # (P, (s/2)^2)
    win[win == 0] = np.nan
    with warnings.catch_warnings():                                        # all-NaN windows -> NaN, silently
        warnings.simplefilter("ignore", RuntimeWarning)
        z = np.nanmedian(win, axis=1) / 1000.0                             # (P,) metres, NaN if all invalid
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1)


def gt_matches(img_points_cam: np.ndarray, cloud_points_c: np.ndarray, T_cloud_to_camera: np.ndarray,
               radius: float) -> np.ndarray:
    """Mutual-NN patch <-> superpoint pairs closer than radius: (P, 3) camera frame (NaN = no depth),
    (M, 3) cloud frame -> (K, 2) int64 [patch_idx, superpoint_idx]."""
    ok = np.flatnonzero(np.isfinite(img_points_cam).all(axis=1))
    if len(ok) == 0 or len(cloud_points_c) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    Ti = np.linalg.inv(T_cloud_to_camera)
    in_cloud = img_points_cam[ok] @ Ti[:3, :3].T + Ti[:3, 3]               # (P', 3)
    m = mutual_nn_matches(in_cloud, cloud_points_c.astype(np.float64), radius)
    return np.stack([ok[m[:, 0]], m[:, 1]], axis=1).astype(np.int64)


def _sample_file(cache_dir: Path, seed: int) -> Path:
    return cache_dir / f"sample_{seed}.npz"


def build_sample(seed: int, width: int, height: int, stride: int, radius: float, pre: dict[str, Any],
                 cloud_views: int, cache_dir: Path) -> Path:
    """Render sample ``seed``, preprocess its cloud (re-centred), compute GT matches, write one npz."""
    out = _sample_file(cache_dir, seed)
    if out.exists():
        return out
    s = make_rgbd_sample(seed, width, height, cloud_views)
    center = s.cloud.mean(0)
    ci = prepare_cloud(s.cloud - center, pre, s.cloud_colors.astype(np.float64) / 255.0)
    shift = np.eye(4)
    shift[:3, 3] = center
    T = s.T_cloud_to_camera @ shift                                        # centred cloud frame -> camera
    pts = patch_points(s.depth, s.K, stride)
    matches = gt_matches(pts, ci.points_c, T, radius)
    rng = np.random.default_rng([seed, 99])
    sub = (s.cloud - center)[rng.choice(len(s.cloud), min(METRIC_POINTS, len(s.cloud)), replace=False)]
    arrays = {"image": s.image, "K": s.K, "T_cloud_to_camera": T, "img_points": pts.astype(np.float32),
              "points_c": ci.points_c, "patch_feats": ci.patch_feats.astype(np.float16),
              "point_feats": ci.point_feats, "normals_c": ci.normals_c, "metric_points": sub.astype(np.float32),
              "patch_colors": ci.patch_colors.astype(np.float16),
              "matches": matches, "overlap": np.array(s.overlap), "stride": np.array(stride),
              "radius": np.array(radius)}
    return save_npz(out, arrays)


def _build_one(args: tuple[Any, ...]) -> str:
    return str(build_sample(*args[:-1], Path(args[-1])))


def build_cache(seeds: Iterable[int], width: int, height: int, stride: int, radius: float, pre: Any,
                cache_dir: Path, cloud_views: int = 5, workers: int = 1, desc: str = "i2c samples") -> list[Path]:
    """Build (or reuse) the npz of every seed, in parallel, with a progress bar and ETA -> the file paths."""
    seeds = list(seeds)
    pre_d = dataclasses.asdict(pre) if dataclasses.is_dataclass(pre) else dict(pre)
    todo = [(s, width, height, stride, radius, pre_d, cloud_views, str(cache_dir)) for s in seeds
            if not _sample_file(cache_dir, s).exists()]
    run_jobs(_build_one, todo, workers, desc, "sample", chunksize=4)
    return [_sample_file(cache_dir, s) for s in seeds]


@dataclass(frozen=True)
class I2CSample:
    """One (augmented) training / validation sample."""

    image: np.ndarray              # (H, W, 3) float32 RGB in [0, 1]
    K: np.ndarray                  # (3, 3) float64
    img_pixels: np.ndarray         # (P, 2) float32 patch centres (u, v)
    img_points: np.ndarray         # (P, 3) float32 GT patch points, camera frame, NaN without depth
    cloud: CloudInputs             # superpoint inputs in the (augmented) cloud frame
    metric_points: np.ndarray      # (n, 3) float32 cloud points for the RMSE, same frame as ``cloud``
    T_cloud_to_camera: np.ndarray  # (4, 4) float64 GT pose of the augmented cloud frame
    matches: np.ndarray            # (K, 2) int64 [patch_idx, superpoint_idx]
    overlap: float
    seed: int


def color_jitter(image: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """Photometric augmentation of a float RGB image in [0, 1] (H, W, 3) -> same, clipped: gamma, brightness,
    contrast, saturation, per-channel gain (white balance) and Gaussian pixel noise."""
    x = np.clip(image, 0.0, 1.0) ** np.exp(rng.uniform(-0.25, 0.25) * strength)
    x = x * np.exp(rng.uniform(-0.3, 0.3) * strength)                                    # brightness
    mean = x.mean()
    x = (x - mean) * np.exp(rng.uniform(-0.3, 0.3) * strength) + mean                    # contrast
    gray = x.mean(axis=2, keepdims=True)
    x = (x - gray) * np.exp(rng.uniform(-0.4, 0.3) * strength) + gray                    # saturation
    x = x * np.exp(rng.uniform(-0.08, 0.08, size=3) * strength)                          # white balance
    x = x + rng.normal(0.0, rng.uniform(0.0, 0.02) * strength, size=x.shape)            # sensor noise
    return np.clip(x, 0.0, 1.0).astype(np.float32)


def cloud_color_jitter(colors: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Milder photometric change of the cloud's colours (another capture's exposure and white balance):
    (..., 3) in [0, 1] -> same, clipped."""
    x = colors * np.exp(rng.uniform(-0.2, 0.2)) * np.exp(rng.uniform(-0.05, 0.05, size=3))
    return np.clip(x, 0.0, 1.0).astype(np.float32)


class I2CSampler:
    """Draws cached samples with fresh augmentation (``augment=False``: the cached frame, unjittered)."""

    def __init__(self, files: list[Path], min_matches: int = 8) -> None:
        self.files = [f for f in files if f.exists()]
        self.min_matches = min_matches
        self._cache: dict[int, dict[str, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.files)

    def _load(self, i: int) -> dict[str, np.ndarray]:
        if i not in self._cache:
            with np.load(self.files[i]) as z:
                self._cache[i] = {k: z[k] for k in z.files}
        return self._cache[i]

    def get(self, i: int, rng: np.random.Generator | None, augment: bool = True, jitter: bool = True) -> I2CSample:
        """Sample i; with ``augment`` (and an rng) in a random cloud frame, plus colour jitter if ``jitter``."""
        z = self._load(i)
        image = z["image"].astype(np.float32) / 255.0
        A = np.eye(4)
        colors = z["patch_colors"].astype(np.float32) if "patch_colors" in z else None
        if augment and rng is not None:
            if jitter:
                image = color_jitter(image, rng)
                if colors is not None:
                    colors = cloud_color_jitter(colors, rng)
            A[:3, :3] = random_rotation(rng)
            A[:3, 3] = rng.uniform(-1.0, 1.0, 3)
        R, t = A[:3, :3], A[:3, 3]
        pc = (z["points_c"].astype(np.float64) @ R.T + t).astype(np.float32)
        nc = (z["normals_c"].astype(np.float64) @ R.T).astype(np.float32)
        cloud = CloudInputs(np.zeros((0, 3), np.float32), pc, z["patch_feats"].astype(np.float32),
                            z["point_feats"], nc, patch_colors=colors)
        metric = (z["metric_points"].astype(np.float64) @ R.T + t).astype(np.float32)
        h, w = image.shape[:2]
        return I2CSample(image=image, K=z["K"], img_pixels=patch_grid(w, h, int(z["stride"])),
                         img_points=z["img_points"], cloud=cloud, metric_points=metric,
                         T_cloud_to_camera=z["T_cloud_to_camera"] @ np.linalg.inv(A), matches=z["matches"],
                         overlap=float(z["overlap"]), seed=int(self.files[i].stem.split("_")[-1]))

    def sample(self, rng: np.random.Generator) -> I2CSample:
        """A random sample with at least ``min_matches`` GT matches (tries a few, then takes what it got)."""
        for _ in range(20):
            s = self.get(int(rng.integers(len(self.files))), rng)
            if len(s.matches) >= self.min_matches:
                return s
        return s
