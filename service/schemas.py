"""Request and response models (the OpenAPI document is generated from these)."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

if TYPE_CHECKING:
    from service.pipeline import RegistrationResult
    from service.pipeline.image_to_cloud import ImageToCloudResult
    from service.pipeline.nonrigid import NonRigidResult

EXAMPLE_T = [[1.0, 0.0, 0.0, 0.1], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]


class IntrinsicsModel(BaseModel):
    """Pinhole intrinsics of the uploaded image, pixels, OpenCV convention (integer pixel centres)."""

    model_config = ConfigDict(extra="forbid")
    fx: float = Field(..., gt=0, allow_inf_nan=False, description="focal length along u, pixels")
    fy: float = Field(..., gt=0, allow_inf_nan=False, description="focal length along v, pixels")
    cx: float = Field(..., allow_inf_nan=False, description="principal point u, pixels (inside the image)")
    cy: float = Field(..., allow_inf_nan=False, description="principal point v, pixels (inside the image)")


class RegisterOptions(BaseModel):
    """Options shared by multipart form fields and the JSON body."""

    model_config = ConfigDict(extra="forbid")
    mode: str = Field("rigid", pattern="^(rigid|nonrigid|image_to_cloud)$", description="rigid: one 4x4 "
                      "transformation; nonrigid: correspondences and a dense flow for a deforming source (README: "
                      "Non-rigid mode); image_to_cloud: the camera pose of an image (files image, cloud and "
                      "optional depth) in a cloud (README: Image-to-cloud mode)")
    num_steps: int | None = Field(None, ge=1, le=100, description="DDIM steps S (default: the model's, see /models)")
    seed: int = Field(0, ge=0, le=2**32 - 1, description="seed of the initial noise and RANSAC (same seed, same answer)")
    voxel_size: float | None = Field(None, ge=0.005, le=0.5, allow_inf_nan=False,
                                     description="m; fine grid for ICP and fitness (the network's grids are fixed)")
    refine: bool = Field(True, description="ICP on the fine grid after RANSAC (point-to-plane; point-to-point "
                                           "with dof 4 / 3)")
    units: str = Field("m", pattern="^(m|cm|mm)$", description="units of the uploaded coordinates (m, cm, mm); "
                       "the answer's translation is in the same units")
    return_steps: bool = Field(False, description="also return the pose read off x_t at every DDIM step")
    timeout_ms: int | None = Field(None, ge=100, le=3_600_000, description="deadline for this request; past it the "
                                   "work stops and the answer is 504 (default: DIFFREG_REQUEST_TIMEOUT_S)")
    num_hypotheses: int | None = Field(None, ge=1, le=16, description="K independent DDIM chains (seeds (seed, k)); "
                                       "each gives a pose, the best-supported one is the answer (default: the "
                                       "server's DIFFREG_DEFAULT_HYPOTHESES, 3)")


    return_warped: bool = Field(False, description="mode=nonrigid: also return the warped source (source + flow)")
    match_threshold: float | None = Field(None, ge=0.0, le=1.0, allow_inf_nan=False,
                                          description="mode=nonrigid: plan mass a mutual-max entry needs to become "
                                          "a correspondence (default: the model's)")
    dof: int = Field(6, description="6: full rigid; 4: yaw about `gravity` + translation (both clouds "
                     "gravity-aligned); 3: translation only")
    gravity: list[float] | None = Field(None, min_length=3, max_length=3, description="up axis for dof=4 "
                                        "(default [0, 0, 1]), in both clouds' frames")
    init: list[list[float]] | None = Field(None, description="4x4 initial guess (source -> target); it competes "
                                           "as a hypothesis")
    trust_radius: float | None = Field(None, gt=0, allow_inf_nan=False,
                                       description="with init: discard answers whose translation is farther than "
                                       "this from init's (same units as the clouds)")
    trust_angle: float = Field(180.0, gt=0, le=180, allow_inf_nan=False,
                               description="with init: discard answers rotated more than this (deg) from init's "
                               "rotation")
    intrinsics: IntrinsicsModel | None = Field(None, description="mode=image_to_cloud (required): the image's "
                                               "{fx, fy, cx, cy} in pixels (a JSON object in a form field)")
    depth_scale: float | None = Field(None, gt=0, le=1e6, allow_inf_nan=False, description="mode=image_to_cloud: "
                                      "depth value / depth_scale = metres (default 1000: millimetres)")
    rgb_route: str = Field("auto", pattern="^(auto|depth|matching)$", description="mode=image_to_cloud without "
                           "depth: depth = predict a depth map, then register it in 3-D (the default when the "
                           "server has the depth model); matching = learned 2-D / 3-D matches + PnP; auto = the "
                           "server's default (see /readyz image_to_cloud.rgb.routes)")

    @field_validator("num_steps", "seed", "timeout_ms", "num_hypotheses", "dof", mode="before")
    @classmethod
    def _not_a_boolean(cls, v: Any) -> Any:
        """JSON true / false would pass as 1 / 0 (pydantic's lax int); a client that sends one has a bug."""
        if isinstance(v, bool):
            raise ValueError("must be an integer, not a boolean")
        return v

    @model_validator(mode="after")
    def _check_prior(self) -> "RegisterOptions":
        if self.dof not in (3, 4, 6):
            raise ValueError("dof must be 6, 4 or 3")
        if self.gravity is not None and not (np.isfinite(self.gravity).all() and np.linalg.norm(self.gravity) > 1e-9):
            raise ValueError("gravity must be a finite non-zero 3-vector")
        if self.init is not None:
            t = np.asarray(self.init, dtype=np.float64)
            if t.shape != (4, 4) or not np.isfinite(t).all():
                raise ValueError("init must be a finite 4x4 matrix")
            r = t[:3, :3]
            if not (np.allclose(r @ r.T, np.eye(3), atol=1e-4) and np.linalg.det(r) > 0
                    and np.allclose(t[3], [0, 0, 0, 1], atol=1e-9)):
                raise ValueError("init must be rigid: orthonormal rotation with det +1 and last row [0, 0, 0, 1]")
        if self.trust_radius is not None and self.init is None:
            raise ValueError("trust_radius needs init")
        if self.mode != "image_to_cloud" and (self.intrinsics is not None or self.depth_scale is not None):
            raise ValueError("intrinsics and depth_scale need mode=image_to_cloud")
        if self.mode == "image_to_cloud":
            if self.intrinsics is None:
                raise ValueError("mode=image_to_cloud needs intrinsics: a JSON object {\"fx\": .., \"fy\": .., "
                                 "\"cx\": .., \"cy\": ..} in pixels of the uploaded image")
            other = [k for k, bad in (("dof", self.dof != 6), ("gravity", self.gravity is not None),
                                      ("init", self.init is not None), ("return_steps", self.return_steps),
                                      ("return_warped", self.return_warped),
                                      ("match_threshold", self.match_threshold is not None)) if bad]
            if other:
                raise ValueError(f"{', '.join(other)}: not available with mode=image_to_cloud")
        elif self.mode == "nonrigid":
            rigid_only = [k for k, bad in (("dof", self.dof != 6), ("gravity", self.gravity is not None),
                                           ("init", self.init is not None), ("refine", self.refine is False),
                                           ("num_hypotheses", (self.num_hypotheses or 1) > 1),
                                           ("return_steps", self.return_steps)) if bad]
            if rigid_only:
                raise ValueError(f"{', '.join(rigid_only)}: rigid-mode option(s), not available with mode=nonrigid")
        elif self.return_warped or self.match_threshold is not None:
            raise ValueError("return_warped and match_threshold need mode=nonrigid")
        return self


class RegisterJSON(RegisterOptions):
    source: list[list[float]] = Field(..., description="source points, [[x, y, z], ...] in metres")
    target: list[list[float]] = Field(..., description="target points, [[x, y, z], ...] in metres")


class ModelRef(BaseModel):
    name: str
    version: str


class HypothesisModel(BaseModel):
    transformation: list[list[float]] = Field(..., description="4x4 coarse pose of this chain (before ICP)")
    score: float = Field(..., description="fitness of that pose on the fine clouds (the ranking key)")
    inlier_ratio: float
    num_inliers: int
    chain: int = Field(..., description="index k of the DDIM chain (its noise is seeded by (seed, k)); 1000 = the "
                       "backbone's one-shot plan (no denoiser), only with DIFFREG_ONE_SHOT")


class TrustReason(BaseModel):
    feature: str = Field(..., description="a key of `trust_features`")
    value: float
    effect: float = Field(..., description="how much this feature lowers the calibrated logit of `confidence`, "
                          "against an average calibration answer (< 0)")
    why: str = Field(..., description="what a bad value of this feature means")


class RegisterResponse(BaseModel):
    mode: str = Field("rigid", description="the mode that answered")
    transformation: list[list[float]] = Field(..., description="4x4, maps source points into the target frame",
                                              examples=[EXAMPLE_T])
    fitness: float = Field(..., description="share of source points with a target point within 2 x voxel_size")
    inlier_rmse: float = Field(..., description="RMSE (m) over those points")
    inlier_ratio: float = Field(..., description="share of correspondences that are RANSAC inliers")
    correspondences: list[tuple[int, int, float]] = Field(..., description="[source index, target index, confidence]; "
                                               "indices into the uploaded clouds (nearest point to each superpoint)")
    num_correspondences: int
    num_superpoints: dict[str, int]
    num_steps: int
    seed: int
    voxel_size: float = Field(..., description="m; fine grid for fitness and ICP (see voxel_size_source)")
    voxel_size_source: str = Field(..., description="'request', or 'auto': max(trained 2.5 cm grid, the source's "
                                   "median point spacing)")
    warnings: list[str] = Field(default_factory=list, description="e.g. a scale that suggests wrong units")
    refined: bool
    hypotheses: list[HypothesisModel] = Field(..., description="one per DDIM chain, best first; "
                                              "`transformation` is the first one, refined")
    ambiguity: float = Field(..., ge=0.0, le=1.0, description="share of hypothesis score held by poses that "
                             "disagree with the answer (> 10 deg or > 0.2 m): 0 = all chains agree")
    status: str | None = Field(None, description="ok | uncertain | failed (calibrated; absent without a calibration)")
    confidence: float | None = Field(None, ge=0.0, le=1.0, description="calibrated probability that the answer is "
                                     "within 15 deg / 0.3 m of the truth (README: Trust)")
    estimated_overlap: float = Field(..., description="share of the source with target support after alignment")
    trust_features: dict[str, float] = Field(..., description="the inputs of `confidence`")
    trust_reasons: list[TrustReason] = Field(
        default_factory=list, description="when `status` is not ok: the features that lower `confidence` most, "
        "largest first (README: Trust)")
    prior: dict[str, Any] = Field(..., description="constraints used: dof, gravity, init, trust region, and "
                                  "whether the init itself was the best-supported answer")
    step_transformations: list[list[list[float]]] | None = Field(
        None, description="pose read off x_t at each DDIM step (with return_steps=true)")
    second_look: str | None = Field(None, description="only with DIFFREG_SECOND_LOOK=swap, when the first answer was "
                                    "not ok: kept (the first answer) or taken (the second look's, target to source, "
                                    "inverted; its status and confidence)")
    timings_ms: dict[str, float]
    model: ModelRef
    request_id: str


class NonRigidResponse(BaseModel):
    mode: str = Field("nonrigid", description="the mode that answered")
    correspondences: list[tuple[int, int, float]] = Field(..., description="[source index, target index, confidence]: "
                                                          "the anchors of the flow (indices into the uploaded clouds)")
    num_correspondences: int
    flow: list[list[float]] = Field(..., description="one [dx, dy, dz] per uploaded source point, in the request's "
                                    "units: source[i] + flow[i] is where that point is in the target")
    flow_supported_ratio: float = Field(..., description="share of source points with an anchor within "
                                        "max_anchor_distance; the others take the flow of the rigid part")
    unsupported_indices: list[int] = Field(..., description="source points whose flow is the rigid part's")
    warped_source: list[list[float]] | None = Field(None, description="source + flow (with return_warped=true)")
    transformation: list[list[float]] = Field(..., description="4x4 best-fit rigid part of the motion (RANSAC on the "
                                              "correspondences), source -> target")
    rigid_inlier_ratio: float = Field(..., description="share of correspondences the rigid part explains within the "
                                      "model's inlier threshold: near 1 = almost rigid, low = strong deformation")
    num_superpoints: dict[str, int]
    num_steps: int
    seed: int
    warnings: list[str] = Field(default_factory=list)
    timings_ms: dict[str, float]
    model: ModelRef
    request_id: str


class PhotometricRefinement(BaseModel):
    kept: bool = Field(..., description="whether the refined pose is the answer (it lowered the photometric cost "
                       "and still sees at least half the cloud points the PnP pose saw)")
    cost_before: float | None = Field(None, description="mean Huber cost per visible cloud point and colour channel, "
                               "image at the finest level, after a per-channel gain and offset fit; PnP pose")
    cost_after: float | None = Field(None, description="the same for the refined pose")
    explained: float | None = Field(None, description="share of the image's colour variation at the visible cloud "
                                    "points that the cloud's colours explain under the refined pose (R^2, 1 = all; "
                                    "absent when the refinement was not kept); a right pose explains most of it")
    visible_points: int = Field(..., description="cloud points the refined pose sees (z-buffered, sub-sampled)")
    moved: float = Field(..., description="how far the answer's camera centre is from the chosen hypothesis's, in the "
                         "cloud's units")
    turned_deg: float = Field(..., description="how far it turned the camera")
    hypotheses_scored: int = Field(0, description="PnP hypotheses scored by how well the cloud's colours explain "
                                   "the image (coarse); moved / turned_deg are from the chosen one")
    candidates_refined: int = Field(0, description="the best distinct ones refined quickly, to choose between them "
                                    "(and the PnP's own pick, where none of them agrees with it)")
    chosen_rank: int = Field(-1, description="the chosen candidate's rank by that score (0 = best; the PnP's own "
                             "pick, where it was added, ranks last; -1 = no choice, the PnP's own pick)")
    changed_hypothesis: bool = Field(False, description="true when the chosen hypothesis is another pose than the "
                                     "one the PnP verification picked (more than 0.2 m or 10 degrees from it)")
    search_rounds: int = Field(0, description="rounds of the search around the chosen pose (pose.photometric_search_"
                               "rounds; 0 = no search)")
    search_improved: bool = Field(False, description="true when the search found a pose nearby that explains more "
                                  "of the image than the chosen one, and the answer is that pose")


class ImageToCloudResponse(BaseModel):
    mode: str = Field("image_to_cloud", description="the mode that answered")
    transformation: list[list[float]] = Field(..., description="4x4 T_cloud_to_camera: p_cam = R p_cloud + t "
                                              "(x right, y down, z forward; pixel = K p_cam / z); translation in "
                                              "the cloud's units", examples=[EXAMPLE_T])
    used_depth: bool = Field(..., description="true: the uploaded depth map was back-projected and registered in "
                             "3-D; false: RGB only (see route)")
    route: str = Field(..., description="rgbd: the uploaded depth; depth: RGB only, a predicted depth map "
                       "registered in 3-D; matching: RGB only, learned 2-D / 3-D matches + PnP")
    depth_scale_correction: float | None = Field(None, description="route depth: the factor the predicted depth "
                                                 "was scaled by to fit the cloud (1 = the network's metric scale "
                                                 "was right)")
    photometric_refinement: PhotometricRefinement | None = Field(
        None, description="route matching with a coloured cloud: the photometric refinement of the PnP pose")
    num_chains: int | None = Field(None, description="route matching: the DDIM chains whose plans were solved; "
                                   "fewer than num_hypotheses when a chain repeated an earlier one's plan (at S = 1 "
                                   "every chain gives the same plan, so one is solved); with pose.grid_shifts, "
                                   "the chains of every patch grid")
    registered: bool = Field(..., description="false when no pose was found (RGB only: PnP had < 6 inliers); the "
                             "transformation is then the identity")
    correspondences: list[tuple[float, float, int, float, float]] = Field(
        ..., description="[u, v, cloud index, confidence, reprojection error px]: a pixel of the uploaded image and "
        "a point of the uploaded cloud; error -1 when the point is behind the camera")
    num_correspondences: int
    num_inliers: int = Field(..., description="correspondences whose reprojection error under the answer is below "
                             "inlier_threshold_px")
    inlier_threshold_px: float = Field(..., description="RGB-D: 5 % of the image width; RGB only: one patch of the "
                                       "model's training size, in the uploaded image's pixels")
    reprojection_error_px: float | None = Field(None, description="median reprojection error of the inliers")
    image_size: dict[str, int]
    intrinsics: dict[str, float]
    num_depth_points: int = Field(..., description="back-projected depth pixels registered (0 without depth)")
    num_superpoints: dict[str, int]
    fitness: float | None = Field(None, description="RGB-D: share of the depth points with a cloud point within 2 x "
                                  "voxel_size after alignment (rigid mode's fitness)")
    inlier_rmse: float | None = Field(None, description="RGB-D: RMSE (m) over those points")
    status: str | None = Field(None, description="RGB-D: ok | uncertain | failed of the 3-D registration (calibrated, "
                               "absent without a calibration); RGB only (route matching): failed without a pose, ok when the photometric "
                               "refinement was kept and explains >= pose.ok_explained (0.7) of the image's colour "
                               "variation, else uncertain (a rule, not calibrated)")
    confidence: float | None = Field(None, ge=0.0, le=1.0, description="RGB-D: calibrated probability that the "
                                     "3-D registration is right (README: Trust)")
    trust_reasons: list[TrustReason] = Field(default_factory=list, description="RGB-D, when `status` is not ok: "
                                             "the features that lower `confidence` most (README: Trust)")
    num_steps: int
    seed: int
    warnings: list[str] = Field(default_factory=list)
    timings_ms: dict[str, float]
    model: ModelRef = Field(..., description="the model that answered: the rigid model for RGB-D, the depth "
                            "model (route depth) or the image-to-cloud model (route matching) for RGB only")
    request_id: str


class Problem(BaseModel):
    """RFC 9457 problem details."""

    type: str
    title: str
    status: int
    detail: str
    request_id: str
    instance: str | None = None


def register_response(result: "RegistrationResult", model: dict[str, str], request_id: str,
                      return_steps: bool, warnings: list[str] = ()) -> dict[str, Any]:  # type: ignore[assignment]
    """The JSON answer of /register, /jobs results and the CLI (one shape everywhere)."""
    return RegisterResponse(
        transformation=result.transformation.tolist(), fitness=result.fitness, inlier_rmse=result.inlier_rmse,
        inlier_ratio=result.inlier_ratio,
        correspondences=[[int(a), int(b), round(float(c), 6)] for a, b, c in result.correspondences],
        num_correspondences=len(result.correspondences), num_superpoints=result.num_superpoints,
        num_steps=result.num_steps, seed=result.seed, voxel_size=result.voxel_size,
        voxel_size_source=result.voxel_size_source, warnings=list(warnings), refined=result.refined,
        hypotheses=[{"transformation": h.transformation.tolist(), "score": round(h.score, 6),
                     "inlier_ratio": round(h.inlier_ratio, 6), "num_inliers": h.num_inliers, "chain": h.chain}
                    for h in result.hypotheses],
        ambiguity=round(result.ambiguity, 6),
        status=result.status, confidence=None if result.confidence is None else round(result.confidence, 6),
        estimated_overlap=round(result.estimated_overlap, 6),
        trust_features={k: round(v, 6) for k, v in result.trust_features.items()}, prior=result.prior,
        trust_reasons=result.trust_reasons,
        step_transformations=[t.tolist() for t in result.step_transformations] if return_steps else None,
        second_look=result.second_look,
        timings_ms=result.timings_ms,
        model=model,
        request_id=request_id,
    ).model_dump(exclude_none=True)


def nonrigid_response(result: "NonRigidResult", model: dict[str, str], request_id: str,
                      warnings: list[str] = ()) -> dict[str, Any]:  # type: ignore[assignment]
    """The JSON answer of /register with mode=nonrigid (and of its /jobs results)."""
    unsupported = np.nonzero(~result.flow_support)[0]
    # a plain dict: pydantic would take seconds on a dense flow of millions of numbers. Its shape is
    # NonRigidResponse's (tests/service/test_nonrigid.py validates answers against that model).
    doc: dict[str, Any] = {
        "mode": "nonrigid",
        "correspondences": [[int(a), int(b), round(float(c), 6)] for a, b, c in result.correspondences],
        "num_correspondences": len(result.correspondences),
        "flow": np.round(result.flow.astype(np.float64), 6).tolist(),
        "flow_supported_ratio": round(float(result.flow_support.mean()) if len(result.flow_support) else 0.0, 6),
        "unsupported_indices": unsupported.tolist(),
        "transformation": result.transformation.tolist(), "rigid_inlier_ratio": round(result.rigid_inlier_ratio, 6),
        "num_superpoints": result.num_superpoints, "num_steps": result.num_steps, "seed": result.seed,
        "warnings": list(warnings), "timings_ms": result.timings_ms, "model": dict(model), "request_id": request_id}
    if result.warped_source is not None:
        doc["warped_source"] = np.round(result.warped_source, 6).tolist()
    return doc


def image_to_cloud_response(result: "ImageToCloudResult", request_id: str,
                            warnings: list[str] = ()) -> dict[str, Any]:  # type: ignore[assignment]
    """The JSON answer of /register with mode=image_to_cloud (and of its /jobs results)."""
    rows = [[round(float(u), 2), round(float(v), 2), int(j), round(float(c), 6), round(float(e), 3)]
            for u, v, j, c, e in result.correspondences]
    return ImageToCloudResponse(
        transformation=result.transformation.tolist(), used_depth=result.used_depth, registered=result.registered,
        route=result.route, depth_scale_correction=None if result.depth_scale_correction is None
        else round(result.depth_scale_correction, 6),
        photometric_refinement=None if result.photometric_refinement is None else {
            k: (round(float(v), 6) if isinstance(v, float) else v) for k, v in result.photometric_refinement.items()
            if not (isinstance(v, float) and not math.isfinite(v))},
        num_chains=result.num_chains, correspondences=rows, num_correspondences=len(rows), num_inliers=result.num_inliers,
        inlier_threshold_px=round(result.inlier_threshold_px, 3),
        reprojection_error_px=None if result.reprojection_error_px is None else round(result.reprojection_error_px, 3),
        image_size={"width": result.image_size[0], "height": result.image_size[1]},
        intrinsics=result.intrinsics.as_dict(), num_depth_points=result.num_depth_points,
        num_superpoints=result.num_superpoints,
        fitness=None if result.fitness is None else round(result.fitness, 6),
        inlier_rmse=None if result.inlier_rmse is None else round(result.inlier_rmse, 6),
        status=result.status, confidence=None if result.confidence is None else round(result.confidence, 6),
        trust_reasons=result.trust_reasons, num_steps=result.num_steps, seed=result.seed, warnings=list(warnings), timings_ms=result.timings_ms,
        model=result.model, request_id=request_id,
    ).model_dump(exclude_none=True)
