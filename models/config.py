"""Frozen configuration dataclasses: the single authoring source of every constant shared by training,
export and the service.

Training writes ``DiffRegConfig.to_dict()`` into the checkpoint; export copies it into ``manifest.json``
and into each ONNX graph's ``diffreg.config`` metadata; the service reads it back from the manifest
(it never imports this module, so the dict is the contract).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping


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
    features: str = "ppf"              # patch feature set (service.pipeline.preprocess.FEATURE_SETS): "ppf" is
                                       # mirror-invariant, "oriented" is not (centroid-oriented normals + LRF)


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
    rel_signed: bool = False           # signed cosines + the triple product (n_i x n_j) . d_ij in the pairwise
                                       # embedding (needs oriented normals: preprocess.features "oriented")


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
    icp_method: str = "point_to_plane"  # service.pipeline.pose.refine_icp; "point_to_point" is the older one


@dataclass(frozen=True)
class FlowConfig:
    """Non-rigid output (variant "nonrigid"): correspondences from the last plan, dense flow from anchors."""

    match_threshold: float = 0.1       # plan mass of a mutual-max entry to count as a correspondence
    knn: int = 3                       # anchors per point in the inverse-distance interpolation (official: 3)
    max_anchor_distance: float = 0.1   # m; farther anchors get no weight (official NFMR rule)
    consistency: bool = True           # drop correspondences their neighbours disagree with (service.pipeline.nonrigid)
    refine: bool = True                # anchors from each one's local rigid motion (service.pipeline.nonrigid.refine_anchors)
    refine_neighbours: int = 32        # anchors in each local fit
    refine_sigma: float = 0.12         # m; Gaussian weight width of a neighbour in the local fit
    refine_cut: float = 0.08           # m; neighbours (and anchors) the local fit misses by more are left out
    refine_rounds: int = 4             # refits without the neighbours missed by more than refine_cut


class NestedConfig:
    """to_dict / from_dict for a top-level config made of section dataclasses (every variant's config)."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready nested dict (tuples become lists)."""
        return _jsonable(dataclasses.asdict(self))  # type: ignore[call-overload]

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Any:
        """Inverse of ``to_dict``; unknown keys are an error, missing keys take defaults. A section's class is
        that of its default (``default_factory``)."""
        fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        extra = set(d) - set(fields)
        if extra:
            raise ValueError(f"unknown config keys: {sorted(extra)}")
        kw: dict[str, Any] = {}
        for k, v in d.items():
            factory = fields[k].default_factory
            default = factory() if factory is not dataclasses.MISSING else None
            kw[k] = _build(type(default), v) if dataclasses.is_dataclass(default) else v
        return cls(**kw)


@dataclass(frozen=True)
class DiffRegConfig(NestedConfig):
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


def with_overrides(cfg: Any, sets: list[str], refused: Mapping[str, str] | None = None) -> Any:
    """``cfg`` with ``SECTION.KEY=VALUE`` overrides (VALUE parsed as JSON, else kept as a string; a list for a
    tuple field), e.g. ``backbone.feat_dim=144`` or ``backbone.blocks=["self","cross","self","cross"]``.
    An unknown section or key, a key ``refused`` names (as ``SECTION`` or ``SECTION.KEY``, with the reason), or
    a value the config rejects, is a ValueError naming the override."""
    d = cfg.to_dict()
    for item in sets:
        key, sep, raw = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not name:
            raise ValueError(f"override {item!r}: expected SECTION.KEY=VALUE")
        reason = (refused or {}).get(section) or (refused or {}).get(f"{section}.{name}")
        if reason:
            raise ValueError(f"override {item!r} is not allowed: {reason}")
        if not isinstance(d.get(section), dict) or name not in d[section]:
            raise ValueError(f"override {item!r}: no config key {section}.{name}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        old = d[section][name]
        if isinstance(old, (int, float)) and not isinstance(old, bool) and (
                isinstance(value, bool) or not isinstance(value, (int, float))):
            raise ValueError(f"override {item!r}: {section}.{name} takes a number")
        if isinstance(old, list) and not isinstance(value, list):
            raise ValueError(f"override {item!r}: {section}.{name} takes a JSON list")
        d[section][name] = value
    return type(cfg).from_dict(d)


def with_features(cfg: Any, features: str) -> Any:
    """A DiffRegConfig / I2CConfig with another patch feature set: sets ``preprocess.features``, the backbone's
    ``patch_feat_dim`` and (for "oriented") its signed pairwise embedding, so the three always agree."""
    from service.pipeline.preprocess import FEATURE_SETS
    if features not in FEATURE_SETS:
        raise ValueError(f"unknown feature set {features!r}: one of {sorted(FEATURE_SETS)}")
    pre = dataclasses.replace(cfg.preprocess, features=features)
    name = "point" if hasattr(cfg, "point") else "backbone"
    bb = dataclasses.replace(getattr(cfg, name), patch_feat_dim=FEATURE_SETS[features],
                             rel_signed=features == "oriented")
    return dataclasses.replace(cfg, preprocess=pre, **{name: bb})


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


# ---------------------------------------------------------------------------------------------------------
# Image-to-cloud (2D-3D) model, issue #5: its own top-level config (variant "i2c"). New classes only; the
# rigid / non-rigid classes above are reused unchanged (PreprocessConfig for the cloud, BackboneConfig for
# the warm-started point encoder, DiffusionConfig).
# ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ImageBackboneConfig:
    """From-scratch CNN + FPN: RGB (1, 3, H, W) in [0, 1] -> stride-``stride`` patch features (P, feat_dim)."""

    width: int = 160                   # training resolution (4:3, multiples of stride); graphs take any H, W
    height: int = 120
    stride: int = 8                    # patch = stride x stride pixels; P = (H / stride) (W / stride)
    channels: tuple[int, ...] = (32, 64, 96, 128)   # stages at 1/2, 1/4, 1/8, 1/16
    mean: tuple[float, ...] = (0.485, 0.456, 0.406)  # input normalisation, inside the graph
    std: tuple[float, ...] = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class FusionConfig:
    """Cross-modal transformer of the backbone graph: "self" = image self-attention (2-D RoPE on patch
    pixels) + cloud geometric self-attention (rotation-invariant, warm-started from the rigid backbone);
    "cross" = image <- cloud, then cloud <- updated image (no positional code: no shared frame)."""

    blocks: tuple[str, ...] = ("self", "cross", "self", "cross")
    num_heads: int = 4
    rope_pixel: float = 1.0            # 2-D rotary PE unit, in patch strides
    cloud_color: bool = False          # a colour encoder (PointNet over each patch's neighbour RGB and shape
                                       # features) adds to the superpoint features: needs a coloured cloud


@dataclass(frozen=True)
class I2CDenoiserConfig:
    feat_dim: int = 96
    num_heads: int = 4
    blocks: tuple[str, ...] = ("self", "cross", "self", "cross")
    rope_voxel: float = 0.08           # m, 3-D rotary PE grid (as the rigid model)
    rope_pixel: float = 1.0            # patch strides, 2-D rotary PE unit
    time_embed_dim: int = 32
    locality_sigma: float = 0.25       # m, scale of the hypothesis-distance attention / logit bias
    pixel_sigma: float = 2.0           # patch strides, same on the image side
    readoff_max_scale: float = 1000.0  # cap of the posterior scale sqrt(a) / (1 - a) of the x_t read-off


@dataclass(frozen=True)
class I2CMatchingConfig:
    sinkhorn_iterations: int = 3       # official value
    init_bin_score: float = 1.0
    noise: Literal["gaussian"] = "gaussian"   # official 2D-3D RGB-D V2: plain N(0, I), no shift, no sigmoid
    gt_radius: float = 0.125           # m, GT patch <-> superpoint mutual-NN radius (= the coarse grid)


@dataclass(frozen=True)
class I2CPoseConfig:
    """PnP-RANSAC on the final plan's patch <-> superpoint correspondences (NumPy, models/train_i2c.py)."""

    min_confidence: float = 0.05       # plan mass of a mutual-max entry to count as a correspondence
    reprojection_px: float = 8.0       # RANSAC inlier gate in pixels at the training width (one patch)
    ransac_iterations: int = 2000      # 6-point DLT hypotheses
    refine_iterations: int = 10        # Gauss-Newton steps on the inliers


@dataclass(frozen=True)
class I2CConfig(NestedConfig):
    model_name: str = "diffreg-i2c"
    version: str = "0.1.0"
    variant: Literal["i2c"] = "i2c"
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)   # cloud: the rigid values
    point: BackboneConfig = field(default_factory=BackboneConfig)  # encoder + geometric embedding (blocks unused)
    image: ImageBackboneConfig = field(default_factory=ImageBackboneConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    denoiser: I2CDenoiserConfig = field(default_factory=I2CDenoiserConfig)
    matching: I2CMatchingConfig = field(default_factory=I2CMatchingConfig)
    diffusion: DiffusionConfig = field(default_factory=lambda: DiffusionConfig(num_inference_steps=10))
    pose: I2CPoseConfig = field(default_factory=I2CPoseConfig)


def tiny_nonrigid_config() -> DiffRegConfig:
    """The tiny config with the non-rigid lengths, noise and pose settings: golden artifacts and smoke runs."""
    nr = nonrigid_config()
    return dataclasses.replace(tiny_config(), model_name="diffreg-nonrigid-tiny", variant="nonrigid",
                               preprocess=nr.preprocess, matching=nr.matching, pose=nr.pose)


def i2c_config() -> I2CConfig:
    """The image-to-cloud model of issue #5 (trained from scratch; point encoder warm-started from pc2pc)."""
    return I2CConfig()


def tiny_i2c_config() -> I2CConfig:
    """A random-init i2c config small enough for parity tests (d = 24)."""
    return I2CConfig(
        model_name="diffreg-i2c-tiny", version="0.0.0",
        point=BackboneConfig(hidden_dim=16, feat_dim=24, num_heads=2, rel_dim=8),
        image=ImageBackboneConfig(channels=(8, 12, 16, 24)),
        fusion=FusionConfig(blocks=("self", "cross"), num_heads=2),
        denoiser=I2CDenoiserConfig(feat_dim=24, num_heads=2, blocks=("self", "cross"), time_embed_dim=8),
        diffusion=DiffusionConfig(num_inference_steps=4),
    )


@dataclass(frozen=True)
class MonoDepthConfig(NestedConfig):
    """Monocular depth CNN of the RGB-only image-to-cloud route (``models/depth.py``, issue #5).

    RGB (1, 3, H, W) in [0, 1] and the pixel rays (1, 2, H, W) = ((u - cx) / fx, (v - cy) / fy) -> metric
    depth (1, 1, H, W). The rays carry the intrinsics, so the net sees the field of view it must reason in.
    """

    model_name: str = "diffreg-depth"
    version: str = "0.1.0"
    variant: Literal["mono_depth"] = "mono_depth"
    width: int = 160                   # training resolution (4:3); H, W must be multiples of 8
    height: int = 120
    channels: tuple[int, ...] = (32, 64, 128)      # encoder stages at 1/2, 1/4, 1/8
    dilations: tuple[int, ...] = (2, 4, 8)         # context blocks at 1/8 (plus a global-pool branch)
    mean: tuple[float, ...] = (0.485, 0.456, 0.406)
    std: tuple[float, ...] = (0.229, 0.224, 0.225)
    min_depth: float = 0.3             # m: training targets outside [min, max] are ignored
    max_depth: float = 10.0
    init_depth: float = 2.5            # m: the output bias at initialisation


def tiny_depth_config() -> MonoDepthConfig:
    """A random-init depth config small enough for test artifacts and smoke runs."""
    return MonoDepthConfig(model_name="diffreg-depth-tiny", version="0.0.0", channels=(8, 12, 16), dilations=(2,))
