"""RegistrationPipeline: the whole request path, in the order of the data flow.

    points -> re-centre (float64) -> preprocess -> backbone.onnx -> DDIM loop (denoiser.onnx + NumPy)
           -> correspondences -> RANSAC + Procrustes -> optional ICP -> transform in the original frames
"""
from __future__ import annotations

import dataclasses
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, TypeVar

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from service.errors import BadInput, ModelContractError
from service.pipeline.ddim import DdimSchedule
from service.pipeline.hypotheses import Hypothesis, ambiguity, rank, rank_by_confidence, support
from service.pipeline.manifest import ModelManifest
from service.pipeline.pose import (ICP_METHODS, extract_correspondences, fitness_rmse, icp_method,
                                   make_transform, ransac_rigid, refine_icp, rigid_inverse)
from service.pipeline.parse import estimate_spacing
from service.pipeline.preprocess import CloudInputs, prepare_cloud
from service.pipeline.sampler import SampleResult, sample
from service.pipeline.trust import Calibration, Descriptors, trust_features

MIN_SUPERPOINTS = 16
Progress = Callable[[str, int, int], None]   # (stage, done, total); may raise to abort
#: (refined answer T (4, 4), refine: ICP from a pose) -> the pose to answer; see RegistrationPipeline.register
Polish = Callable[[NDArray[np.float64], Callable[[NDArray[np.float64]], NDArray[np.float64]]], NDArray[np.float64]]
SCORE_POINTS = 20000          # fine points used to score each hypothesis
ICP_POINTS = 50000            # fine source points used by ICP (a 2 M-point scan has ~10^5-10^6 fine points)
ICP_TOLERANCE_VOXELS = 0.004  # ICP stops when a step moves no point by 0.4 % of the voxel (0.1 mm at 2.5 cm)
MIN_RANSAC_PER_CHAIN = 5000
DEFAULT_HYPOTHESES = 3        # K: 18/20 -> 20/20 random motions of the real pair (README)
ESCALATE_HYPOTHESES = 8       # K after escalation: when the best of the first K is not "ok" (README, Hypotheses)
ONE_SHOT_CHAIN = 1000         # chain index of the one-shot hypothesis (no DDIM chain has it)
ONE_SHOT_TEMPERATURE = 0.02   # dual-softmax temperature of the one-shot plan (cosine similarities)
ONE_SHOT_MODES = (None, "none", "escalation", "pooled", "only")   # RegistrationPipeline.one_shot
SECOND_LOOK_MODES = (None, "none", "swap")    # RegistrationPipeline.second_look
# beside calibration.json: the calibration of the answers a second-look pipeline gives (export/calibrate.py
# --second-look); calibration.json still ranks, escalates and decides, this one only reports (``register``)
SECOND_LOOK_CALIBRATION = "calibration-second-look.json"
SECOND_LOOK_SUPERPOINTS = 768  # the second look's superpoint cap (bench/rigid_superpoints_probe.py)


def one_shot_plan(src_feats: NDArray[np.floating], ref_feats: NDArray[np.floating], temperature: float
                  ) -> NDArray[np.float32]:
    """The backbone's features matched in one shot, without the denoiser: dual softmax of the cosine
    similarities, (N, d), (M, d) -> (N, M) plan (the coarse matching of GeoTransformer / Lepard)."""
    a = np.asarray(src_feats, np.float64)
    b = np.asarray(ref_feats, np.float64)
    a = a / (np.linalg.norm(a, axis=1, keepdims=True) + 1e-9)
    b = b / (np.linalg.norm(b, axis=1, keepdims=True) + 1e-9)
    s = a @ b.T / temperature
    e = np.exp(s - s.max())
    return ((e / e.sum(1, keepdims=True)) * (e / e.sum(0, keepdims=True))).astype(np.float32)


@dataclass(frozen=True)
class Prior:
    """What the caller already knows. dof: "6" (default), "4" (yaw about ``gravity`` + translation; both
    clouds gravity-aligned), "3" (translation only). init: a 4x4 guess in the frames sent; it competes as a
    hypothesis. trust_radius (m) / trust_angle (deg): answers farther from init are discarded."""

    dof: str = "6"
    gravity: NDArray[np.float64] | None = None
    init: NDArray[np.float64] | None = None
    trust_radius: float | None = None
    trust_angle: float = 180.0

    def acceptor(self, init_c: NDArray[np.float64]) -> Callable[[NDArray[np.float64], NDArray[np.float64]],
                                                                NDArray[np.bool_]]:
        r0, t0 = init_c[:3, :3], init_c[:3, 3]
        cos_max = np.cos(np.radians(min(self.trust_angle, 180.0)))
        radius = float(self.trust_radius if self.trust_radius is not None else np.inf)

        def accept(r: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.bool_]:
            c = (np.einsum("hij,ij->h", r, r0) - 1.0) / 2.0              # cos of the angle between R and R0
            return (np.linalg.norm(t - t0, axis=1) <= radius) & (c >= cos_max - 1e-12)
        return accept

    def describe(self, init_kept: bool) -> dict[str, Any]:
        g = [0.0, 0.0, 1.0] if self.gravity is None else \
            (np.asarray(self.gravity, np.float64) / np.linalg.norm(self.gravity)).tolist()
        return {"dof": int(self.dof), "gravity": g if self.dof == "4" else None, "init": self.init is not None,
                "trust_radius": self.trust_radius, "trust_angle": self.trust_angle if self.init is not None else None,
                "init_kept": init_kept}


@dataclass(frozen=True)
class HypothesisOut:
    transformation: NDArray[np.float64]         # (4, 4) coarse pose (before ICP), original frames
    score: float                                # fitness of that pose (the ranking key)
    inlier_ratio: float
    num_inliers: int
    chain: int


@dataclass
class RegistrationResult:
    transformation: NDArray[np.float64]         # (4, 4) source -> target, original frames
    fitness: float
    inlier_rmse: float
    correspondences: NDArray[np.float64]        # (K, 3) [source index, target index, confidence] (input indices)
    inlier_ratio: float
    num_steps: int
    seed: int
    voxel_size: float
    voxel_size_source: str                      # "request" or "auto" (the trained grid or the scan's spacing)
    refined: bool
    num_superpoints: dict[str, int]
    step_transformations: list[NDArray[np.float64]]   # pose g_theta read off x_t at each DDIM step (best chain)
    hypotheses: list[HypothesisOut]             # ranked, best first; the answer is hypotheses[0] refined
    ambiguity: float                            # see service.pipeline.hypotheses
    trust_features: dict[str, float]            # see service.pipeline.trust
    confidence: float | None                    # calibrated P(correct); None without calibration.json
    status: str | None                          # ok | uncertain | failed; None without calibration.json
    estimated_overlap: float                    # share of the source with target support after alignment
    prior: dict[str, Any]                       # the constraints used (Prior.describe)
    timings_ms: dict[str, float] = field(default_factory=dict)
    trust_reasons: list[dict[str, Any]] = field(default_factory=list)   # why it is not ok (Calibration.reasons)
    second_look: str | None = None              # None: none ran; "kept": it ran, this pass's answer kept; "taken"


def _switch(name: str, mode: str | None, modes: tuple[str | None, ...]) -> str | None:
    """A pipeline switch's value (one_shot, second_look): ``mode`` checked against ``modes``; "none" is None."""
    if mode not in modes:
        raise ValueError(f"{name} {mode!r}: one of {modes}")
    return None if mode == "none" else mode


def _inverted(again: RegistrationResult, first: RegistrationResult,
              fit_first: Callable[[NDArray[np.float64]], tuple[float, float]]) -> RegistrationResult:
    """The second look's answer (target registered to source) as an answer source -> target: poses inverted,
    correspondence columns swapped, fitness / RMSE / estimated overlap recomputed on the first pass's grid (the
    share of the source, as always); trust features, confidence, status, hypotheses' scores and ambiguity are
    the second look's own. Timings: ``first``'s (its stages and ``second_look``, the whole second pass)."""
    t = rigid_inverse(again.transformation)
    fitness, rmse = fit_first(t)
    corr = again.correspondences[:, [1, 0, 2]] if len(again.correspondences) else again.correspondences
    return dataclasses.replace(
        again, transformation=t, fitness=fitness, inlier_rmse=rmse, correspondences=corr,
        estimated_overlap=fitness, voxel_size=first.voxel_size, voxel_size_source=first.voxel_size_source,
        num_superpoints={"source": again.num_superpoints["target"], "target": again.num_superpoints["source"]},
        step_transformations=[rigid_inverse(w) for w in again.step_transformations],
        hypotheses=[dataclasses.replace(h, transformation=rigid_inverse(h.transformation)) for h in again.hypotheses],
        prior=first.prior, timings_ms=first.timings_ms, second_look="taken")


T = TypeVar("T")
R = TypeVar("R")


def _map(fn: Callable[[T], R], items: Iterable[T], workers: int) -> list[R]:
    """``[fn(x) for x in items]`` on up to ``workers`` threads (the NumPy, SciPy and onnxruntime work inside
    releases the GIL), results in order; the first exception is raised after every started call has ended."""
    items = list(items)
    if workers <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(min(workers, len(items)), thread_name_prefix="diffreg") as ex:
        return list(ex.map(fn, items))


class _Timer:
    def __init__(self) -> None:
        self.ms: dict[str, float] = {}

    def __call__(self, name: str) -> "_Timer":
        self._name, self._t0 = name, time.perf_counter()
        return self

    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:               # a stage timed twice (escalation) adds up
        self.ms[self._name] = round(self.ms.get(self._name, 0.0) + (time.perf_counter() - self._t0) * 1000.0, 2)


def backbone_feed(src: CloudInputs, ref: CloudInputs) -> dict[str, NDArray[np.float32]]:
    """The backbone graph's inputs (names as in the manifest) for a pair of prepared clouds."""
    return {"src_patch_feats": src.patch_feats, "src_point_feats": src.point_feats, "src_points_c": src.points_c,
            "src_normals_c": src.normals_c, "ref_patch_feats": ref.patch_feats, "ref_point_feats": ref.point_feats,
            "ref_points_c": ref.points_c, "ref_normals_c": ref.normals_c}


def _fine_index(ci: CloudInputs, sp_idx: NDArray[np.float64], tree: cKDTree) -> NDArray[np.int64]:
    """Superpoint indices -> index of the fine voxel point nearest to each superpoint (``tree`` on points_f)."""
    if len(sp_idx) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.asarray(tree.query(ci.points_c[sp_idx.astype(np.int64)])[1], dtype=np.int64)


def _uploaded_index(ci: CloudInputs, fine_idx: NDArray[np.int64]) -> NDArray[np.int64]:
    """Fine voxel point indices -> index of an uploaded point inside each of those voxels."""
    if ci.points_f_index is None:
        raise RuntimeError("CloudInputs built without points_f_index")
    return ci.points_f_index[np.asarray(fine_idx, dtype=np.int64)]


def _input_index(ci: CloudInputs, sp_idx: NDArray[np.float64], tree: cKDTree) -> NDArray[np.int64]:
    """Superpoint indices -> index of an uploaded point in the fine voxel nearest to each superpoint."""
    return _uploaded_index(ci, _fine_index(ci, sp_idx, tree))


def prepare_checked(points: NDArray[np.float64], pre: dict[str, Any], field_name: str,
                    colors: NDArray[np.float64] | None = None) -> CloudInputs:
    """``prepare_cloud`` (re-centred metres) that refuses, with a 422 naming ``field_name``, a cloud too small
    to hold MIN_SUPERPOINTS superpoints (usually millimetres sent as metres). Every mode's first step."""
    ci = prepare_cloud(points, pre, colors)
    if len(ci.points_c) < MIN_SUPERPOINTS:
        ext = np.ptp(points, axis=0)
        raise BadInput(f"{field_name}: only {len(ci.points_c)} superpoints at the {pre['coarse_voxel']} m grid "
                       f"(cloud extent {ext.round(3).tolist()} m); need {MIN_SUPERPOINTS}. "
                       "Is the cloud in metres?", field=field_name)
    return ci


class RegistrationPipeline:
    """Loaded once per process (the lifespan); ``register`` is thread-safe (ORT sessions are)."""

    def __init__(self, manifest: ModelManifest, threads: int, calibration: Calibration | None = None) -> None:
        self.manifest = manifest
        self.calibration = calibration
        self.config = manifest.config
        self.threads = max(1, int(threads))
        # the K DDIM chains run side by side, one per core, each denoiser call on threads // workers cores
        self.chain_workers = max(1, min(self.threads, DEFAULT_HYPOTHESES))
        self.confidence_ranking = True     # False: by fitness alone, the earlier ranking (bench/escalation.py)
        self.one_shot = None
        self.second_look = None
        self.second_look_calibration: Calibration | None = None   # SECOND_LOOK_CALIBRATION, when present
        method = icp_method(self.config.get("pose", {}))
        if method not in ICP_METHODS:
            raise ModelContractError(f"manifest pose.icp_method {method!r}: this service knows {list(ICP_METHODS)}")
        self.backbone = manifest.open_graph("backbone", threads)
        self.denoiser = manifest.open_graph("denoiser", max(1, self.threads // self.chain_workers))

    @property
    def one_shot(self) -> str | None:
        """The backbone's one-shot plan as a hypothesis (bench/one_shot.py; setting DIFFREG_ONE_SHOT): None = never
        (DDIM chains only; "none" sets it too), "escalation" = with the extra chains when the answer escalates,
        "pooled" = always, "only" = instead of the chains."""
        return self._one_shot

    @one_shot.setter
    def one_shot(self, mode: str | None) -> None:
        self._one_shot = _switch("one_shot", mode, ONE_SHOT_MODES)

    @property
    def second_look(self) -> str | None:
        """A second pass for answers that are not "ok" (DIFFREG_SECOND_LOOK): None = never ("none" sets it too);
        "swap" = the target registered to the source at SECOND_LOOK_SUPERPOINTS superpoints (other superpoints,
        and other features: the backbone's cross-attention is not symmetric), its answer inverted and taken when
        its calibrated confidence is higher (``register``)."""
        return self._second_look

    @second_look.setter
    def second_look(self, mode: str | None) -> None:
        self._second_look = _switch("second_look", mode, SECOND_LOOK_MODES)

    def calibration_mismatch(self) -> str | None:
        """Why the calibrations do not describe the answers this pipeline gives, or None. calibration.json must
        have been collected with this one-shot mode and without a second look (its meta's ``one_shot`` /
        ``second_look``; calibrations older than those keys: none); with a second look on,
        SECOND_LOOK_CALIBRATION must be there, collected with this second look while calibration.json decided."""
        if self.calibration is None:
            return None
        for key, flag, mode in (("one_shot", "one-shot", self.one_shot), ("second_look", "second-look", None)):
            fit, mode = self.calibration.meta.get(key) or "none", mode or "none"
            if fit != mode:
                return (f"calibration.json was collected with {key}={fit}, the pipeline runs {key}={mode}: confidence "
                        f"and status are not calibrated for its answers (refit: export/calibrate.py --{flag} {mode})")
        if self.second_look is None:
            return None
        refit = (f"(fit it: export/calibrate.py --second-look {self.second_look} --collect-with "
                 "<this calibration.json>)")
        sl = self.second_look_calibration
        if sl is None:
            return (f"second_look={self.second_look} without {SECOND_LOOK_CALIBRATION}: confidence and status of its "
                    f"answers come from the single-pass calibration.json, which is not calibrated for them {refit}")
        if (sl.meta.get("second_look") or "none") != self.second_look:
            return (f"{SECOND_LOOK_CALIBRATION} was collected with second_look={sl.meta.get('second_look') or 'none'}, "
                    f"the pipeline runs second_look={self.second_look} {refit}")
        if (sl.meta.get("collected_with") or {}).get("thresholds") != self.calibration.thresholds:
            return (f"{SECOND_LOOK_CALIBRATION} was collected while another calibration.json decided (its "
                    f"collected_with thresholds differ from calibration.json's) {refit}")
        return None

    @classmethod
    def load(cls, model_dir: Path | str, threads: int = 2) -> "RegistrationPipeline":
        """Raises ModelContractError when anything on disk disagrees with the manifest."""
        cals: list[Calibration | None] = []
        for name in ("calibration.json", SECOND_LOOK_CALIBRATION):
            cal_path = Path(model_dir) / name
            try:
                cals.append(Calibration.load(cal_path) if cal_path.exists() else None)
            except (ValueError, KeyError, TypeError) as e:
                raise ModelContractError(f"{cal_path}: unusable calibration: {e}") from e
        pipe = cls(ModelManifest.load(Path(model_dir)), threads, cals[0])
        pipe.second_look_calibration = cals[1] if cals[0] is not None else None   # it reports what calibration.json decided
        return pipe

    def _prepare(self, points: NDArray[np.float64], voxel_size: float | None, field_name: str,
                 max_superpoints: int | None = None) -> CloudInputs:
        pre = dict(self.config["preprocess"])
        if voxel_size is not None:
            pre["voxel_size"] = voxel_size
        if max_superpoints is not None:
            pre["max_superpoints"] = max_superpoints
        return prepare_checked(points, pre, field_name)

    def register(self, source: NDArray[np.floating], target: NDArray[np.floating], *, num_steps: int | None = None,
                 seed: int = 0, voxel_size: float | None = None, refine: bool = True, num_hypotheses: int = DEFAULT_HYPOTHESES,
                 progress: Progress | None = None, prior: Prior | None = None,
                 escalate_to: int | None = ESCALATE_HYPOTHESES, polish: Polish | None = None,
                 second_look: bool = True) -> RegistrationResult:
        """(n, 3), (m, 3) metres, any frames -> RegistrationResult (transform maps source into target).
        ``prior`` (see Prior): a dof constraint and/or an initial guess with a trust region.

        ``num_hypotheses`` K > 1 runs K DDIM chains from independent x_T (seeded by (seed, k)), turns each
        into a pose, ranks them (service.pipeline.hypotheses) and refines the best one. With a calibration,
        poses that disagree are ranked by their calibrated confidence (hypotheses.rank_by_confidence), and
        ``escalate_to`` > K adds chains K..escalate_to-1 when the refined answer of the first K is not "ok",
        then ranks, refines and evaluates again over all of them. A prior ``init`` keeps the fitness ranking
        and K (the guess has no correspondences for the trust features).
        ``polish(T, refine)``: a check of the refined answer T (original frames) by the caller, who knows more
        about the source than points (image_to_cloud: the depth frame's camera); it may return another pose,
        using ``refine`` (this request's ICP, original frames in and out). Status and confidence are those of
        the pose it returns.
        ``progress(stage, done, total)`` is called at every stage start, every DDIM step and every RANSAC
        batch; an exception it raises (a cancelled request, a passed deadline) aborts the work there.
        With ``second_look`` (the pipeline's setting) an answer that is not "ok" gets a second pass, target to
        source (see ``second_look``), unless the request has a prior, a polish hook or ``second_look=False``;
        ``second_look`` in the result says whether it ran and which answer this is. calibration.json decides
        (ranking, escalation, whether to look again, which answer to keep); the answer of such a request, whether
        the second pass ran or not, reports the confidence and status of SECOND_LOOK_CALIBRATION (``_reported``)."""
        kw: dict[str, Any] = dict(num_steps=num_steps, seed=seed, voxel_size=voxel_size, refine=refine,
                                  num_hypotheses=num_hypotheses, progress=progress, escalate_to=escalate_to)
        first, fit_first = self._register_once(source, target, prior=prior, polish=polish, **kw)
        plain = prior is None or (prior.dof == "6" and prior.init is None)
        if self.second_look is None or not second_look or not plain or polish is not None:
            return first
        if first.status in (None, "ok"):
            return self._reported(first)
        t0 = time.perf_counter()
        if progress is not None:   # the second pass's stages read "second_look/<stage>" (a job's progress goes on)
            kw["progress"] = lambda stage, done, total: progress(f"second_look/{stage}", done, total)
        try:
            again: RegistrationResult | None = self._register_once(
                target, source, prior=None, max_superpoints=SECOND_LOOK_SUPERPOINTS, **kw)[0]
        except BadInput:               # the target alone fails a check the source passed: keep the first answer
            again = None
        spent = round((time.perf_counter() - t0) * 1000.0, 2)
        first.timings_ms = {**first.timings_ms, "second_look": spent,          # either answer: the first pass's
                            "total": round(first.timings_ms["total"] + spent, 2)}  # stages plus the second pass
        if again is None or (again.confidence or 0.0) <= (first.confidence or 0.0):
            first.second_look = "kept"
            return self._reported(first)
        return self._reported(_inverted(again, first, fit_first))

    def _reported(self, result: RegistrationResult) -> RegistrationResult:
        """A second-look pipeline's answer (whether the second pass ran or not) with the confidence, status and
        reasons of SECOND_LOOK_CALIBRATION, fit on exactly such answers; calibration.json, which ranked the
        chains and decided whether to look again and which answer to keep, stays the judge of the passes.
        Without that file the answer keeps calibration.json's (calibration_mismatch says so)."""
        cal = self.second_look_calibration
        if cal is None or result.status is None:
            return result
        conf = cal.confidence(result.trust_features)
        status = cal.status(conf)
        result.confidence, result.status = conf, status
        result.trust_reasons = cal.reasons(result.trust_features) if status != "ok" else []
        return result

    def _register_once(self, source: NDArray[np.floating], target: NDArray[np.floating], *, num_steps: int | None,
                       seed: int, voxel_size: float | None, refine: bool, num_hypotheses: int,
                       progress: Progress | None, prior: Prior | None, escalate_to: int | None,
                       polish: Polish | None = None, max_superpoints: int | None = None
                       ) -> tuple[RegistrationResult, Callable[[NDArray[np.float64]], tuple[float, float]]]:
        """One pass of ``register`` (``max_superpoints`` overrides the manifest's cap) -> its result and the
        fitness of any pose (original frames) on this pass's fine grid, (fitness, inlier RMSE)."""
        t_start = time.perf_counter()
        timer = _Timer()
        tick: Progress = progress or (lambda stage, done, total: None)
        tick("preprocess", 0, 1)
        cfg, pose_cfg = self.config, self.config["pose"]
        src64, ref64 = np.asarray(source, np.float64), np.asarray(target, np.float64)
        c_src, c_ref = src64.mean(0), ref64.mean(0)                        # re-centre before float32 work
        with timer("preprocess"):
            src, ref = _map(lambda a: self._prepare(*a, max_superpoints), [(src64 - c_src, voxel_size, "source"),
                                                                           (ref64 - c_ref, voxel_size, "target")],
                            self.threads)
            src_f, ref_f = src.points_f.astype(np.float64), ref.points_f.astype(np.float64)
            ref_tree, src_tree = cKDTree(ref_f), cKDTree(src_f)
            score_pts = src_f[::max(1, len(src_f) // SCORE_POINTS)]         # fitness of K hypotheses on <= ~20 k
        tick("backbone", 0, 1)
        with timer("backbone"):
            bb = self.backbone.run(**backbone_feed(src, ref))
        schedule = DdimSchedule.from_manifest(self.manifest.data["schedule"], num_steps)
        feats = {"src_feats": bb["src_feats"], "ref_feats": bb["ref_feats"],
                 "src_points_c": src.points_c, "ref_points_c": ref.points_c}
        desc = Descriptors.of(bb["src_feats"], bb["ref_feats"], ref.points_c, cfg["preprocess"]["coarse_voxel"])
        if voxel_size:
            vs, vs_source = float(voxel_size), "request"
        else:   # automatic: the trained grid, or the scan's own spacing when it is sparser (fitness threshold 2 vs)
            spacing = estimate_spacing(src_f, sample=2000, rng_seed=0, field="source")
            vs, vs_source = max(float(cfg["preprocess"]["voxel_size"]), round(spacing, 4)), "auto"
        prior = prior or Prior()
        eye3 = np.eye(3)
        uncentre = lambda t: make_transform(eye3, c_ref) @ t @ make_transform(eye3, -c_src)  # noqa: E731
        centre = lambda t: make_transform(eye3, -c_ref) @ t @ make_transform(eye3, c_src)    # noqa: E731
        init_c = None if prior.init is None else centre(np.asarray(prior.init, np.float64))
        accept = None if init_c is None or prior.trust_radius is None else prior.acceptor(init_c)
        k_hyp = max(1, int(num_hypotheses))
        iters = max(MIN_RANSAC_PER_CHAIN, int(pose_cfg["ransac_iterations"]) // k_hyp)
        total_steps = k_hyp * schedule.num_steps
        n_sp = (len(src.points_c), len(ref.points_c))
        steps_done, lock = [0], threading.Lock()

        def on_step(i: int, n: int) -> None:
            with lock:
                steps_done[0] += 1
                done = steps_done[0]
            tick("denoise", done, total_steps)

        def run_chain(k: int) -> tuple[Hypothesis, float, float]:
            """One DDIM chain from x_T seeded by (seed, k) -> its pose hypothesis, denoise ms, pose ms.
            Deterministic in k alone, so chains may run side by side (the answer does not depend on it).
            k = ONE_SHOT_CHAIN: the backbone's own one-shot plan instead of a DDIM chain (``one_shot_plan``)."""
            tick("denoise", steps_done[0], total_steps)
            t0 = time.perf_counter()
            if k == ONE_SHOT_CHAIN:
                res = SampleResult(one_shot_plan(bb["src_feats"], bb["ref_feats"], ONE_SHOT_TEMPERATURE), [])
            else:
                res = sample(self.denoiser, schedule, feats, n_sp, np.random.default_rng([seed, k]),
                             float(cfg["matching"]["noise_scale"]), on_step)
            t1 = time.perf_counter()
            corr = extract_correspondences(res.x0_pred, float(pose_cfg["min_confidence"]))
            s_pts = src.points_c[corr[:, 0].astype(np.int64)].astype(np.float64)
            r_pts = ref.points_c[corr[:, 1].astype(np.int64)].astype(np.float64)
            rr = ransac_rigid(s_pts, r_pts, corr[:, 2], float(pose_cfg["inlier_threshold"]), iters,
                              np.random.default_rng([seed, k, 1]), tick=lambda: tick("pose", k, k_hyp),
                              dof=prior.dof, gravity=prior.gravity, accept=accept)
            score, _ = fitness_rmse(score_pts, ref_tree, rr.transform_src_to_ref, 2.0 * vs)
            hyp = Hypothesis(rr.transform_src_to_ref, score, float(rr.inlier_mask.mean()) if len(corr) else 0.0,
                             int(rr.inlier_mask.sum()), k, corr, rr.inlier_mask, res.warps,
                             float(res.x0_pred.sum()) / max(1, min(res.x0_pred.shape)))
            return hyp, (t1 - t0) * 1000.0, (time.perf_counter() - t1) * 1000.0

        first = [ONE_SHOT_CHAIN] if self.one_shot == "only" else \
            list(range(k_hyp)) + ([ONE_SHOT_CHAIN] if self.one_shot == "pooled" else [])
        with timer("chains"):
            outs = _map(run_chain, first, min(self.chain_workers, len(first)))
        hyps: list[Hypothesis] = [o[0] for o in outs]
        k_final = max(k_hyp, int(escalate_to or 0))
        icp_src = src_f[::max(1, -(-len(src_f) // ICP_POINTS))]

        def icp(t_c: NDArray[np.float64]) -> NDArray[np.float64]:            # the refinement, re-centred frames
            return refine_icp(icp_src, ref_tree, ref_f, t_c, float(pose_cfg["icp_max_distance"]),
                              int(pose_cfg["icp_iterations"]), prior.dof, prior.gravity, icp_method(pose_cfg),
                              workers=self.threads, tolerance=ICP_TOLERANCE_VOXELS * vs)
        while True:                    # once, or twice when the answer of the first K chains is not "ok"
            with timer("rank"):
                ranked = self._rank(hyps, src, src_f, ref_f, src_tree, ref_tree, vs, score_pts, init_c, desc)
            best = ranked[0]
            chains = [h for h in ranked if h.chain >= 0]
            transform_c, corr = best.transform_c, chains[0].correspondences
            warps = (best if best.chain >= 0 else chains[0]).warps
            if refine:
                tick("refine", 0, 1)
                with timer("refine"):
                    refined_c = icp(transform_c)
                    if accept is None or accept(refined_c[None, :3, :3], refined_c[None, :3, 3])[0]:
                        transform_c = refined_c                # ICP may not leave the trust region
                if polish is not None:
                    with timer("polish"):
                        transform_c = centre(polish(uncentre(transform_c), lambda t: uncentre(icp(centre(t)))))
            with timer("evaluate"):
                fitness, rmse = fitness_rmse(src_f, ref_tree, transform_c, 2.0 * vs, self.threads)
                top = chains[0]
                trust_f = trust_features(transform_c, src_f, ref_f, src_tree, ref_tree, vs, fitness, score_pts,
                                       top.correspondences, top.inlier_mask, src.points_c, support(chains), k_hyp, desc)
                conf = self.calibration.confidence(trust_f) if self.calibration else None
                status = self.calibration.status(conf) if self.calibration and conf is not None else None
            if k_final <= k_hyp or init_c is not None or status in (None, "ok"):
                break
            total_steps = k_final * schedule.num_steps                  # escalate: chains k_hyp .. k_final - 1
            extra = list(range(k_hyp, k_final)) + ([ONE_SHOT_CHAIN] if self.one_shot == "escalation" else [])
            with timer("chains"):
                more = _map(run_chain, extra, min(self.chain_workers, len(extra)))
            outs += more
            hyps += [o[0] for o in more]
            k_hyp = k_final
        timer.ms["denoise"] = round(sum(o[1] for o in outs), 2)      # summed over chains (they may overlap:
        timer.ms["pose"] = round(sum(o[2] for o in outs), 2)         # "chains" is their wall time)
        with timer("evaluate"):
            src_idx = _input_index(src, corr[:, 0], src_tree)
            ref_idx = _input_index(ref, corr[:, 1], ref_tree)
            reasons = self.calibration.reasons(trust_f) if self.calibration and status not in (None, "ok") else []
        timer.ms["total"] = round((time.perf_counter() - t_start) * 1000.0, 2)

        def fit_original(t: NDArray[np.float64]) -> tuple[float, float]:
            return fitness_rmse(src_f, ref_tree, centre(t), 2.0 * vs, self.threads)
        return RegistrationResult(
            transformation=uncentre(transform_c),
            fitness=fitness, inlier_rmse=rmse,
            correspondences=np.stack([np.asarray(src_idx, np.float64), np.asarray(ref_idx, np.float64), corr[:, 2]], 1)
            if len(corr) else np.zeros((0, 3)),
            inlier_ratio=chains[0].inlier_ratio,
            num_steps=schedule.num_steps, seed=seed, voxel_size=vs, voxel_size_source=vs_source, refined=refine,
            num_superpoints={"source": len(src.points_c), "target": len(ref.points_c)},
            step_transformations=[uncentre(w.astype(np.float64)) for w in warps],
            hypotheses=[HypothesisOut(uncentre(h.transform_c), h.score, h.inlier_ratio, h.num_inliers, h.chain)
                        for h in ranked],
            ambiguity=ambiguity(chains), prior=prior.describe(init_kept=init_c is not None and best.chain < 0),
            trust_features=trust_f, confidence=conf,
            status=status,
            estimated_overlap=fitness,
            timings_ms=timer.ms,
            trust_reasons=reasons,
        ), fit_original

    def _confidence(self, h: Hypothesis, agreeing: int, k_hyp: int, src: CloudInputs, src_f: NDArray[np.float64],
                    ref_f: NDArray[np.float64], src_tree: cKDTree, ref_tree: cKDTree, vs: float,
                    score_pts: NDArray[np.float64], desc: Descriptors) -> float:
        """Calibrated confidence of one coarse hypothesis (its fitness on score_pts, support = agreeing)."""
        assert self.calibration is not None
        f = trust_features(h.transform_c, src_f, ref_f, src_tree, ref_tree, vs, h.score, score_pts,
                           h.correspondences, h.inlier_mask, src.points_c, agreeing, k_hyp, desc)
        return self.calibration.confidence(f)

    def _rank(self, hyps: list[Hypothesis], src: CloudInputs, src_f: NDArray[np.float64], ref_f: NDArray[np.float64],
              src_tree: cKDTree, ref_tree: cKDTree, vs: float, score_pts: NDArray[np.float64],
              init_c: NDArray[np.float64] | None, desc: Descriptors) -> list[Hypothesis]:
        """Chains' hypotheses -> ranked, best first. With a prior init the guess competes as one more
        hypothesis under the fitness ranking (it has no correspondences for the trust features); without a
        calibration the ranking is by fitness."""
        if init_c is not None or self.calibration is None or not self.confidence_ranking:
            extra = []
            if init_c is not None:                      # the caller's guess competes as one more hypothesis
                score, _ = fitness_rmse(score_pts, ref_tree, init_c, 2.0 * vs)
                extra = [Hypothesis(init_c, score, 0.0, 0, -1, np.zeros((0, 3)), np.zeros(0, bool), [], 0.0)]
            return rank(hyps + extra)
        return rank_by_confidence(hyps, lambda h, n: self._confidence(h, n, len(hyps), src, src_f, ref_f,
                                                                       src_tree, ref_tree, vs, score_pts, desc))

    def info(self) -> dict[str, Any]:
        return self.manifest.info()
