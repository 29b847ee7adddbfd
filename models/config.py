"""Frozen configuration dataclasses: the single authoring source of every constant shared by training,
export and the service.

Training writes ``DiffRegConfig.to_dict()`` into the checkpoint; export copies it into ``manifest.json``
and into each ONNX graph's ``diffreg.config`` metadata; the service reads it back from the manifest
(it never imports this module, so the dict is the contract).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal


@dataclass(frozen=True)
class PreprocessConfig:
    """Point preprocessing (NumPy, shared by training and service via ``service.pipeline.preprocess``)."""

    voxel_size: float = 0.025          # m, the "fine" grid used for refinement and fitness
    feature_voxel: float = 0.05        # m, grid of the points that feed the local encoder
    coarse_voxel: float = 0.125        # m, superpoint grid (paper: 0.1 m; coarser keeps CPU training fast)
    max_superpoints: int = 512         # FPS cap per cloud after the coarse grid
    normal_k: int = 16                 # kNN for PCA normals on the feature grid
    patch_k: int = 32                  # neighbours per superpoint fed to the local encoder
    patch_radius: float = 0.3          # m, distance normaliser for patch features
    match_radius: float = 0.075        # m, GT superpoint match radius (paper: 0.06 m at a 0.1 m grid)


@dataclass(frozen=True)
class BackboneConfig:
    patch_feat_dim: int = 7            # per-neighbour rotation-invariant features (see preprocess.patch_features)
    point_feat_dim: int = 4            # per-superpoint rotation-invariant features
    hidden_dim: int = 64
    feat_dim: int = 96                 # d; divisible by 6 (rotary PE) and by num_heads
    num_heads: int = 4
    blocks: tuple[str, ...] = ("self", "cross", "self", "cross")
    rel_dim: int = 16                  # pairwise geometric embedding (point-pair feature) width
    rel_freqs: int = 6                 # distance sinusoids
    rel_sigma: float = 0.2             # m, distance scale of the sinusoids


@dataclass(frozen=True)
class DenoiserConfig:
    feat_dim: int = 96
    num_heads: int = 4
    blocks: tuple[str, ...] = ("self", "cross", "self", "cross")
    rope_voxel: float = 0.08           # m, rotary PE grid (official 3DMatch value)
    time_embed_dim: int = 32


@dataclass(frozen=True)
class MatchingConfig:
    sinkhorn_iterations: int = 3       # official value; the plan is not fully doubly stochastic (deliberate)
    init_bin_score: float = 1.0
    noise: Literal["rigid", "deformable"] = "rigid"   # paper eq. (4): rigid f_eps noise, or Gaussian + sigmoid
    noise_scale: float = 1.5           # rigid noise f_eps(e) = sign(e) * frac(|e|) * noise_scale
    topk_factor: float = 1.0           # K = topk_factor * max(N, M) entries for the weighted Procrustes
    power_iterations: int = 12         # repeated squarings of Horn's 4x4 matrix (rotation without SVD)


@dataclass(frozen=True)
class DiffusionConfig:
    num_train_timesteps: int = 1000
    beta_schedule: Literal["cosine", "linear"] = "cosine"
    cosine_s: float = 0.008
    prediction_type: Literal["x0"] = "x0"
    num_inference_steps: int = 10
    eta: float = 0.0                   # deterministic DDIM; randomness only from the seeded x_T


@dataclass(frozen=True)
class PoseConfig:
    inlier_threshold: float = 0.1      # m, RANSAC inlier gate on coarse correspondences
    ransac_iterations: int = 50000     # 3-point samples; most are rejected by the edge-length check first
    min_confidence: float = 0.0        # drop correspondences with lower plan mass
    icp_max_distance: float = 0.05     # m
    icp_iterations: int = 20


@dataclass(frozen=True)
class FlowConfig:
    """Non-rigid output (variant "nonrigid"): correspondences from the last plan, dense flow from anchors."""

    match_threshold: float = 0.1       # plan mass of a mutual-max entry to count as a correspondence
    knn: int = 3                       # anchors per point in the inverse-distance interpolation (official: 3)
    max_anchor_distance: float = 0.1   # m; farther anchors get no weight (official NFMR rule)
    consistency: bool = True           # drop correspondences their neighbours disagree with (service.pipeline.nonrigid)


@dataclass(frozen=True)
class DiffRegConfig:
    model_name: str = "diffreg-pc2pc"
    version: str = "0.2.0"
    variant: Literal["pc2pc", "nonrigid"] = "pc2pc"
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    denoiser: DenoiserConfig = field(default_factory=DenoiserConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready nested dict (tuples become lists)."""
        return _jsonable(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "DiffRegConfig":
        """Inverse of ``to_dict``; unknown keys are an error, missing keys take defaults."""
        kw: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if f.name not in d:
                continue
            v = d[f.name]
            sub = _SUB.get(f.name)
            kw[f.name] = _build(sub, v) if sub else v
        extra = set(d) - {f.name for f in dataclasses.fields(cls)}
        if extra:
            raise ValueError(f"unknown config keys: {sorted(extra)}")
        return cls(**kw)


_SUB = {
    "preprocess": PreprocessConfig,
    "backbone": BackboneConfig,
    "denoiser": DenoiserConfig,
    "matching": MatchingConfig,
    "diffusion": DiffusionConfig,
    "pose": PoseConfig,
    "flow": FlowConfig,
}


def _build(cls: type, d: dict[str, Any]) -> Any:
    names = {f.name: f for f in dataclasses.fields(cls)}
    extra = set(d) - set(names)
    if extra:
        raise ValueError(f"unknown {cls.__name__} keys: {sorted(extra)}")
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}
    return cls(**kw)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def tiny_config() -> DiffRegConfig:
    """A random-init config small enough for golden test artifacts (< 1 MB of graphs)."""
    return DiffRegConfig(
        model_name="diffreg-pc2pc-tiny",
        version="0.0.0",
        backbone=BackboneConfig(hidden_dim=16, feat_dim=24, num_heads=2, blocks=("self", "cross"), rel_dim=8),
        denoiser=DenoiserConfig(feat_dim=24, num_heads=2, blocks=("self", "cross"), time_embed_dim=8),
        diffusion=DiffusionConfig(num_inference_steps=4),
    )


NONRIGID_SCALE = 0.4   # 4DMatch grids are 0.4x the 3DMatch ones (coarse 0.04 vs 0.1 m in the official configs)


def nonrigid_config() -> DiffRegConfig:
    """The 4DMatch-like model: every length of the rigid config times NONRIGID_SCALE, Gaussian + sigmoid noise.

    Lengths only: the backbone inputs are distances divided by ``patch_radius`` and the rotary codes are
    positions divided by ``rope_voxel``, so a rigid checkpoint sees a shape at this scale exactly as it saw a
    room 2.5x bigger; that is why the non-rigid model is warm-started from the rigid one.
    The denoiser keeps the rigid warp: the paper (Sec. 3.3) uses rigid warping for deformable registration
    too, and without a warp x_t would not reach g_theta at all, so more steps could not change anything.
    """
    r, k = PreprocessConfig(), NONRIGID_SCALE
    return DiffRegConfig(
        model_name="diffreg-nonrigid", version="0.1.0", variant="nonrigid",
        preprocess=PreprocessConfig(voxel_size=0.01, feature_voxel=r.feature_voxel * k,
                                    coarse_voxel=r.coarse_voxel * k, max_superpoints=r.max_superpoints,
                                    normal_k=r.normal_k, patch_k=r.patch_k, patch_radius=r.patch_radius * k,
                                    match_radius=r.match_radius * k),
        backbone=BackboneConfig(rel_sigma=BackboneConfig().rel_sigma * k),
        denoiser=DenoiserConfig(rope_voxel=DenoiserConfig().rope_voxel * k),
        matching=MatchingConfig(noise="deformable"),
        pose=PoseConfig(inlier_threshold=0.04, icp_max_distance=0.02),
    )
