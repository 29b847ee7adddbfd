"""Training/validation pairs from the procedural scenes in ``models.data.synthetic``.

Scenes are generated from integer seeds (train and test seed ranges are disjoint). Generating a scene and
preprocessing its fragments costs seconds, while a training step costs a fraction of one, so
``build_cache`` writes each scene's preprocessed fragments once (``cache/<split>/scene_<seed>.npz``,
reproducible from the seed and deleted freely); ``PairSampler`` then draws pairs from the cache with a fresh
random SO(3) frame for *both* clouds every time. Because the backbone inputs are rotation-invariant, rotating
a cached fragment only rotates its superpoint coordinates, exactly as if it had been preprocessed in the new
frame.
"""
from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
from tqdm import tqdm

from models.config import PreprocessConfig
from models.data.synthetic import make_scene_fragments, pair_overlap, random_rotation
from service.pipeline.preprocess import CloudInputs, mutual_nn_matches, prepare_cloud

NUM_FRAGMENTS = 8


def save_npz(out: Path, arrays: dict[str, np.ndarray]) -> Path:
    """Atomic ``np.savez``: a half-written cache file never has the final name. -> out."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, out)
    return out


def run_jobs(fn: Callable[[Any], Any], jobs: list[Any], workers: int, desc: str, unit: str,
             chunksize: int = 1) -> None:
    """``fn`` over ``jobs`` with a progress bar and ETA: in this process with one worker, else a process pool."""
    if not jobs:
        return
    if workers <= 1:
        for job in tqdm(jobs, desc=f"generating {desc}", unit=unit):
            fn(job)
        return
    with ProcessPoolExecutor(max_workers=workers) as ex:
        for _ in tqdm(ex.map(fn, jobs, chunksize=chunksize), total=len(jobs), desc=f"generating {desc}", unit=unit):
            pass


def _scene_file(cache_dir: Path, seed: int) -> Path:
    return cache_dir / f"scene_{seed}.npz"


def build_scene(seed: int, pre: dict[str, Any], cache_dir: Path, keep_fine: bool = False) -> Path:
    """Generate scene ``seed``, preprocess its fragments (re-centred), write one npz: -> its path."""
    out = _scene_file(cache_dir, seed)
    if out.exists():
        return out
    frags = make_scene_fragments(seed, NUM_FRAGMENTS)
    arrays: dict[str, np.ndarray] = {}
    for f_i, frag in enumerate(frags):
        pts = frag.points.astype(np.float64)
        center = pts.mean(0)
        ci = prepare_cloud(pts - center, pre)
        t_c = np.eye(4)
        t_c[:3, 3] = center
        arrays[f"T{f_i}"] = frag.T_frag_to_world @ t_c                     # centred frame -> world
        arrays[f"pc{f_i}"], arrays[f"patch{f_i}"], arrays[f"pt{f_i}"] = ci.points_c, ci.patch_feats, ci.point_feats
        arrays[f"nc{f_i}"] = ci.normals_c
        if keep_fine:
            arrays[f"pf{f_i}"] = ci.points_f
        arrays[f"raw{f_i}"] = frag.points[:: max(1, len(frag.points) // 20000)]  # for overlap only
    pairs = []
    for i in range(len(frags)):
        for j in range(len(frags)):
            if i == j:
                continue
            t_ij = np.linalg.inv(frags[j].T_frag_to_world) @ frags[i].T_frag_to_world
            ov = pair_overlap(arrays[f"raw{i}"], arrays[f"raw{j}"], t_ij)
            if ov >= 0.05:
                pairs.append((i, j, ov))
    for f_i in range(len(frags)):
        del arrays[f"raw{f_i}"]
    arrays["pairs"] = np.array(pairs, dtype=np.float64).reshape(-1, 3)
    arrays["num_fragments"] = np.array(len(frags))
    return save_npz(out, arrays)


def _build_one(args: tuple[int, dict[str, Any], str, bool]) -> str:
    seed, pre, cache_dir, keep_fine = args
    return str(build_scene(seed, pre, Path(cache_dir), keep_fine))


def build_cache(seeds: Iterable[int], pre: PreprocessConfig, cache_dir: Path, workers: int = 2,
                keep_fine: bool = False, desc: str = "scenes") -> list[Path]:
    """Build (or reuse) the npz of every seed, in parallel, with a progress bar and ETA."""
    seeds = list(seeds)
    pre_d = dataclasses.asdict(pre)
    jobs = [(s, pre_d, str(cache_dir), keep_fine) for s in seeds]
    run_jobs(_build_one, [j for j in jobs if not _scene_file(cache_dir, j[0]).exists()], workers, desc, "scene")
    return [_scene_file(cache_dir, s) for s in seeds]


@dataclass(frozen=True)
class TrainPair:
    src: CloudInputs
    ref: CloudInputs
    transform_src_to_ref: np.ndarray      # (4, 4) float64
    matches: np.ndarray                   # (P, 2) int64 GT superpoint matches
    overlap: float
    src_warped: np.ndarray | None = None  # (N, 3) non-rigid GT: source superpoints in the target frame


def _rotated(ci: CloudInputs, r: np.ndarray) -> CloudInputs:
    return CloudInputs((ci.points_f @ r.T).astype(np.float32), (ci.points_c @ r.T).astype(np.float32),
                       ci.patch_feats, ci.point_feats, (ci.normals_c @ r.T).astype(np.float32))


class PairSampler:
    """Draws pairs from cached scenes, stratified by overlap bin, each in fresh random frames."""

    def __init__(self, files: list[Path], match_radius: float,
                 bins: tuple[tuple[float, float], ...] = ((0.1, 0.3), (0.3, 0.6), (0.6, 1.01)),
                 bin_weights: tuple[float, ...] | None = None) -> None:
        """``bin_weights``: how often each overlap bin is drawn (normalised over the non-empty bins; default equal)."""
        if bin_weights is not None and (len(bin_weights) != len(bins) or min(bin_weights) < 0 or sum(bin_weights) <= 0):
            raise ValueError(f"bin_weights {bin_weights} must be {len(bins)} non-negative numbers, not all 0")
        self.files, self.match_radius, self.bins = files, match_radius, bins
        self._cache: dict[int, Any] = {}
        self.index: list[list[tuple[int, int, int, float]]] = [[] for _ in bins]
        for f_i, f in enumerate(files):
            with np.load(f) as z:
                for i, j, ov in z["pairs"]:
                    for b, (lo, hi) in enumerate(bins):
                        if lo <= ov < hi:
                            self.index[b].append((f_i, int(i), int(j), float(ov)))
        self._weighted: tuple[list[list[tuple[int, int, int, float]]], np.ndarray] | None = None
        if bin_weights is not None:                # the bins drawn and their probabilities, fixed once
            chosen = [(b, w) for b, w in zip(self.index, bin_weights) if b and w > 0]
            if not chosen:
                raise ValueError(f"no training pairs in the bins weighted {bin_weights}")
            p = np.array([w for _, w in chosen], float)
            self._weighted = ([b for b, _ in chosen], p / p.sum())

    def _scene(self, f_i: int) -> Any:
        if f_i not in self._cache:
            with np.load(self.files[f_i]) as z:
                self._cache[f_i] = {k: z[k] for k in z.files}
        return self._cache[f_i]

    def _fragment(self, z: Any, i: int) -> CloudInputs:
        pf = z.get(f"pf{i}", np.zeros((0, 3), np.float32))
        return CloudInputs(pf, z[f"pc{i}"], z[f"patch{i}"], z[f"pt{i}"], z[f"nc{i}"])

    def get(self, f_i: int, i: int, j: int, ov: float, rng: np.random.Generator) -> TrainPair:
        z = self._scene(f_i)
        r_s, r_r = random_rotation(rng), random_rotation(rng)
        src, ref = _rotated(self._fragment(z, i), r_s), _rotated(self._fragment(z, j), r_r)
        t_s, t_r = np.eye(4), np.eye(4)
        t_s[:3, :3], t_r[:3, :3] = r_s, r_r
        # rotated src -> centred src -> world -> centred ref -> rotated ref
        transform = t_r @ np.linalg.inv(z[f"T{j}"]) @ z[f"T{i}"] @ np.linalg.inv(t_s)
        src_in_ref = src.points_c.astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]
        matches = mutual_nn_matches(src_in_ref, ref.points_c.astype(np.float64), self.match_radius)
        return TrainPair(src, ref, transform, matches, ov)

    def sample(self, rng: np.random.Generator) -> TrainPair:
        if self._weighted is None:             # equal weights: the draw of every committed model but 0.5.0
            nonempty = [b for b in self.index if b]
            b = nonempty[int(rng.integers(len(nonempty)))]
        else:
            drawn, p = self._weighted
            b = drawn[int(rng.choice(len(drawn), p=p))]
        return self.get(*b[int(rng.integers(len(b)))], rng=rng)

    def fixed_pairs(self, count: int, lo: float, hi: float, seed: int = 0) -> list[TrainPair]:
        """Deterministic evaluation pairs with overlap in [lo, hi): one or more per scene, round-robin."""
        rng = np.random.default_rng(seed)
        cands = [c for b in self.index for c in b if lo <= c[3] < hi]
        by_scene: dict[int, list[tuple[int, int, int, float]]] = {}
        for c in cands:
            by_scene.setdefault(c[0], []).append(c)
        order = [by_scene[k] for k in sorted(by_scene)]
        for lst in order:
            rng.shuffle(lst)  # type: ignore[arg-type]
        picked: list[tuple[int, int, int, float]] = []
        r = 0
        while len(picked) < count and any(r < len(lst) for lst in order):
            for lst in order:
                if r < len(lst) and len(picked) < count:
                    picked.append(lst[r])
            r += 1
        return [self.get(*c, rng=rng) for c in picked]
