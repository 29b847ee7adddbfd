"""Rendered RGB + clean metric depth views for the monocular depth net (``models/depth.py``, issue #5).

Rooms and looks are those of ``models.data.rgbd`` (same seed -> same furnished, textured room). Each room gives
``views`` images: view 0 is exactly the image-to-cloud query camera of that seed (``rgbd._query_view`` with
its random stream), the others are further views accepted with the same checks (own random streams), so
the net sees the poses the RGB-only mode is asked about. Targets are the renderer's clean depth (no sensor
noise: the net should learn the geometry, not the Kinect's artefacts); pixels without a hit or outside
[min_depth, max_depth] are 0 (ignored by the loss).

Cache: one ``room_<seed>.npz`` per room under ``cache_dir`` (image uint8 (V, H, W, 3), depth float16 (V, H, W)),
built in parallel with a progress bar; ``MonoSampler`` draws augmented batches (colour jitter of
``i2c_dataset.color_jitter``, horizontal flips).
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np

from models.data import rgbd
from models.data.dataset import run_jobs, save_npz
from models.data.i2c_dataset import color_jitter
from models.data.synthetic import make_scene


def render_views(seed: int, views: int, width: int, height: int, min_depth: float, max_depth: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Room ``seed`` -> images (views, H, W, 3) uint8 and clean depths (views, H, W) float32 (0 = invalid)."""
    scene = make_scene(seed)
    look = rgbd.make_look(scene, seed)
    search = rgbd.camera_for(*rgbd._SEARCH_SIZE)
    search_rays = search.ray_grid()
    cam = rgbd.camera_for(width, height)
    rays = cam.ray_grid()
    images, depths = [], []
    for k in range(views):
        stream = [int(seed), 11] if k == 0 else [int(seed), 31, k]
        view, _ = rgbd._query_view(scene, np.random.default_rng(stream), search, search_rays)
        img, depth, prim = rgbd.render_image(scene, look, cam, rgbd._pose_matrix(view),
                                             np.random.default_rng([int(seed), 13 if k == 0 else 33, k]), rays)
        ok = (prim >= 0) & np.isfinite(depth) & (depth >= min_depth) & (depth <= max_depth)
        images.append(img)
        depths.append(np.where(ok, depth, 0.0).astype(np.float32))
    return np.stack(images), np.stack(depths)


def _room_file(cache_dir: Path, seed: int) -> Path:
    return cache_dir / f"room_{seed}.npz"


def _build_one(job: tuple) -> None:
    seed, views, width, height, lo, hi, cache_dir = job
    out = _room_file(Path(cache_dir), seed)
    if out.exists():
        return
    img, depth = render_views(seed, views, width, height, lo, hi)
    save_npz(out, {"image": img, "depth": depth.astype(np.float16)})


def build_cache(seeds: Iterable[int], views: int, width: int, height: int, min_depth: float, max_depth: float,
                cache_dir: Path, workers: int = 1) -> list[Path]:
    """Render (or reuse) every room's views -> the npz paths."""
    seeds = list(seeds)
    todo = [(s, views, width, height, min_depth, max_depth, str(cache_dir)) for s in seeds
            if not _room_file(cache_dir, s).exists()]
    run_jobs(_build_one, todo, workers, "depth views", "room", chunksize=8)
    return [_room_file(cache_dir, s) for s in seeds]


class MonoSampler:
    """All cached views in memory; ``batch`` draws augmented (image float32 (B, 3, H, W), depth (B, 1, H, W))."""

    def __init__(self, files: list[Path]) -> None:
        imgs, deps = [], []
        for f in files:
            with np.load(f) as z:
                imgs.append(z["image"])
                deps.append(z["depth"])
        self.images = np.concatenate(imgs)
        self.depths = np.concatenate(deps)

    def __len__(self) -> int:
        return len(self.images)

    def batch(self, rng: np.random.Generator, size: int, augment: bool = True,
              index: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        idx = rng.integers(0, len(self), size) if index is None else index
        xs, ds = [], []
        for i in idx:
            x = self.images[i].astype(np.float32) / 255.0
            d = self.depths[i].astype(np.float32)
            if augment:
                x = color_jitter(x, rng)
                if rng.random() < 0.5:
                    x, d = x[:, ::-1], d[:, ::-1]
            xs.append(x.transpose(2, 0, 1))
            ds.append(d[None])
        return np.ascontiguousarray(np.stack(xs)), np.ascontiguousarray(np.stack(ds))
