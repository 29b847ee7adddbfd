"""Is the answer right? Features the model knows, a logistic calibration fit on training pairs, a status.

    features (per request, see trust_features):
        fitness            share of source points with a target point within 2 voxels (after ICP)
        sharpness          fitness at 2 voxels / fitness at 8 voxels: of the source points *near* the target,
                           the share that lie *on* it (a right pose puts surfaces on surfaces, a wrong one
                           leaves them a few cm apart)
        support            share of the K hypotheses that agree with the best one
        log_inliers        log(1 + RANSAC inliers of the best chain)
        log_mutual_inliers log(1 + those inliers that are mutual maxima of the chain's matching matrix)
        inlier_extent      thinnest extent of the inliers (sqrt of the smallest eigenvalue of the covariance of
                           their source superpoints, m): ~0 when only one plane (a floor, a wall) is matched,
                           which any two rooms can do
        free_space         of the points of one cloud that fall inside the other's convex hull (shrunk by 5 cm),
                           the share farther than 4 voxels from it, the worse of the two directions: surfaces
                           crossing the other scan's interior, where that scan saw empty space
        free_space_share   the same count over all the points (not only those inside)
        descriptor_agreement     of the source superpoints the pose puts within one superpoint spacing of a
                                 target superpoint, the share whose neighbour is among their 3 most similar
                                 target descriptors (backbone features, cosine): the model's own check that
                                 the surfaces laid on each other are the same surfaces
        log_descriptor_agreeing  log(1 + that number of agreeing superpoints)
    logit      = w . standardised(features) + b                    (L2-regularised logistic regression)
    confidence = sigmoid(a * logit + c)                            (Platt scaling fit on out-of-fold logits)
    status     = "ok" if confidence >= thresholds.ok, "failed" if < thresholds.failed, else "uncertain"

"correct" means RRE < 15 deg and RTE < 0.3 m (the benchmark criterion). The calibration is fit by
export/calibrate.py on pairs from the training seed range only (never the held-out test seeds); the Platt
step and both thresholds are chosen on out-of-fold (scene-grouped cross-validated) confidences, so they see
what the calibration does on pairs it was not fit on. bench/trust.py measures it on held-out pairs. Pure
NumPy / SciPy; no I/O except Calibration.load / save.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, QhullError, cKDTree

F64 = NDArray[np.float64]
FEATURES = ("fitness", "sharpness", "support", "log_inliers", "log_mutual_inliers", "inlier_extent", "free_space",
            "free_space_share", "descriptor_agreement", "log_descriptor_agreeing")
FREE_SPACE_POINTS = 4000       # points of each cloud tested against the other's hull
HULL_POINTS = 2000             # points the hull is built from
HULL_MARGIN = 0.05             # m: the hull is shrunk by this much (a point on the other's boundary is not inside)
FREE_SPACE_VOXELS = 4.0        # farther than this many voxels from the other cloud = in its free space
SHARPNESS_VOXELS = 8.0
DESCRIPTOR_TOP = 3             # descriptor_agreement: a geometric neighbour among this many most similar descriptors


DESCRIPTOR_NEIGHBOURS = 3      # descriptor_agreement: target superpoints within the radius a source one may agree with


def _unit_rows(x: NDArray[np.floating]) -> F64:
    x = np.asarray(x, np.float64)
    return x / (np.linalg.norm(x, axis=1, keepdims=True) + 1e-12)


@dataclass(frozen=True)
class Descriptors:
    """The backbone's superpoint features of one pair, prepared once per request for descriptor_agreement
    (which runs for every hypothesis ranked and for the answer): unit rows and the target superpoints' tree."""
    src_unit: F64                              # (N, d) source features, unit length
    ref_unit: F64                              # (M, d) target features, unit length
    ref_tree: cKDTree                          # over the (M, 3) target superpoints (re-centred frame)
    radius: float                              # m: superpoints this close overlap (the superpoint grid)

    @classmethod
    def of(cls, src_feats: NDArray[np.floating], ref_feats: NDArray[np.floating],
           ref_superpoints: NDArray[np.floating], radius: float) -> "Descriptors":
        return cls(_unit_rows(src_feats), _unit_rows(ref_feats), cKDTree(np.asarray(ref_superpoints, np.float64)),
                   float(radius))


# Why a confidence is low, in words: per feature, its natural direction (+1: higher means a better answer) and
# what a bad value of it means. Calibration.reasons reports a feature only when the fitted weight has its
# natural sign: with correlated features a weight can flip (fitness's does), and "fitness is high, so the
# answer is doubtful" would explain nothing.
REASONS: dict[str, tuple[int, str]] = {
    "fitness": (1, "few source points lie on the target after the alignment"),
    "sharpness": (1, "the aligned surfaces lie a few cm apart instead of on each other"),
    "support": (1, "the diffusion hypotheses disagree on the pose"),
    "log_inliers": (1, "few correspondences agree with the pose (RANSAC inliers)"),
    "log_mutual_inliers": (1, "few of the agreeing correspondences are mutual best matches"),
    "inlier_extent": (1, "the agreeing correspondences lie on one plane (a floor, a wall), which any two rooms share"),
    "free_space": (-1, "surfaces of one scan cross space the other scan saw as empty"),
    "free_space_share": (-1, "surfaces of one scan cross space the other scan saw as empty"),
    "descriptor_agreement": (1, "the surfaces the pose lays on each other do not look alike to the model"),
    "log_descriptor_agreeing": (1, "the surfaces the pose lays on each other do not look alike to the model"),
}


def _apply(transform: F64, points: NDArray[np.floating]) -> F64:
    return points.astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]


def mutual_mask(correspondences: F64) -> NDArray[np.bool_]:
    """Which correspondences (K, 3) [src, ref, conf] are mutual maxima of the plan they were read from.

    extract_correspondences keeps the union of row and column maxima above a threshold, so the row maximum of
    any source superpoint that has a correspondence is among them (likewise for columns): an entry is its row's
    maximum iff no kept entry of that row is larger, and mutual iff it is also its column's maximum."""
    if len(correspondences) == 0:
        return np.zeros(0, dtype=bool)
    r, c = correspondences[:, 0].astype(np.int64), correspondences[:, 1].astype(np.int64)
    w = correspondences[:, 2]
    row_max = np.full(r.max() + 1, -np.inf)
    col_max = np.full(c.max() + 1, -np.inf)
    np.maximum.at(row_max, r, w)
    np.maximum.at(col_max, c, w)
    return (w >= row_max[r]) & (w >= col_max[c])


def inlier_extent(points: F64) -> float:
    """(n, 3) -> sqrt of the smallest eigenvalue of their covariance (m); 0 with fewer than 4 points."""
    if len(points) < 4:
        return 0.0
    return float(np.sqrt(max(np.linalg.eigvalsh(np.cov(points.T))[0], 0.0)))


def free_space(points: F64, other: F64, other_tree: cKDTree, far: float, margin: float = HULL_MARGIN
               ) -> tuple[float, float]:
    """points (already in other's frame) vs the cloud ``other``: (share of the points inside other's hull
    shrunk by ``margin`` that are farther than ``far`` from other, the same count / all points).
    (0, 0) when the hull is degenerate (a planar or tiny cloud): no evidence either way."""
    if len(points) == 0 or len(other) < 4:
        return 0.0, 0.0
    try:
        eq = ConvexHull(other[::max(1, len(other) // HULL_POINTS)]).equations
    except (QhullError, ValueError):
        return 0.0, 0.0
    inside = (points @ eq[:, :3].T + eq[:, 3]).max(1) < -margin
    if not inside.any():
        return 0.0, 0.0
    d, _ = other_tree.query(points[inside], k=1, distance_upper_bound=far)
    n_far = int((~np.isfinite(d)).sum())
    return n_far / int(inside.sum()), n_far / len(points)


def descriptor_agreement(transform: F64, src_superpoints: NDArray[np.floating], desc: Descriptors,
                         top: int = DESCRIPTOR_TOP) -> tuple[float, int]:
    """Do the superpoints the pose puts on each other also look alike to the backbone?

    Source superpoints moved by ``transform`` that land within ``desc.radius`` of a target superpoint overlap
    geometrically; such a superpoint *agrees* when one of those target superpoints (its DESCRIPTOR_NEIGHBOURS
    nearest within the radius) is among the ``top`` most similar target descriptors of its row (cosine of the
    backbone features). A right pose puts matching surfaces on each other, so their descriptors (trained to
    match) agree; a wrong pose that lines up a floor or a wall puts look-alike but not matching superpoints
    together, whose rank among hundreds of similar planar descriptors is near random.
    -> (agreeing / overlapping, agreeing); (0, 0) when nothing overlaps."""
    m = desc.ref_tree.n
    if len(src_superpoints) == 0 or m == 0:
        return 0.0, 0
    moved = _apply(transform, src_superpoints)
    d, j = desc.ref_tree.query(moved, k=min(DESCRIPTOR_NEIGHBOURS, m), distance_upper_bound=desc.radius)
    d, j = d.reshape(len(moved), -1), j.reshape(len(moved), -1)
    near = np.isfinite(d)
    rows = np.flatnonzero(near.any(1))
    if len(rows) == 0:
        return 0.0, 0
    sim = desc.src_unit[rows] @ desc.ref_unit.T                           # (overlapping, M)
    kth = -np.partition(-sim, min(top, m) - 1, axis=1)[:, min(top, m) - 1]
    jj = np.where(near[rows], j[rows], 0)
    s_near = np.where(near[rows], np.take_along_axis(sim, jj, 1), -np.inf)
    agree = int((s_near.max(1) >= kth).sum())
    return agree / len(rows), agree


def trust_features(transform: F64, src_points: F64, ref_points: F64, src_tree: cKDTree, ref_tree: cKDTree,
                   voxel: float, fitness: float, score_points: F64, correspondences: F64,
                   inlier_mask: NDArray[np.bool_], src_superpoints: NDArray[np.floating], support: int,
                   num_hypotheses: int, descriptors: Descriptors | None = None) -> dict[str, float]:
    """The features of one answer (see the module doc), all in the re-centred frames.

    transform (4, 4): the answer, source -> target; src_points / ref_points: the fine clouds (with their
    trees); voxel: the fitness grid; fitness: of the answer at 2 voxels; score_points: the fine source subset
    the hypotheses are scored on; correspondences (K, 3) / inlier_mask (K,): of the best chain, with
    src_superpoints (N, 3) that its source indices point into; support: hypotheses agreeing with the best of
    num_hypotheses."""
    vs = max(float(voxel), 1e-9)
    d, _ = ref_tree.query(_apply(transform, score_points), k=1, distance_upper_bound=SHARPNESS_VOXELS * vs)
    near, on = int(np.isfinite(d).sum()), int((d < 2.0 * vs).sum())
    mask = np.asarray(inlier_mask, bool)
    corr = np.asarray(correspondences, np.float64).reshape(-1, 3)
    mutual = mutual_mask(corr)
    inl_pts = np.asarray(src_superpoints, np.float64)[corr[mask, 0].astype(np.int64)]
    a = _apply(transform, src_points[::max(1, len(src_points) // FREE_SPACE_POINTS)])
    b = _apply(np.linalg.inv(transform), ref_points[::max(1, len(ref_points) // FREE_SPACE_POINTS)])
    fs_a = free_space(a, ref_points, ref_tree, FREE_SPACE_VOXELS * vs)
    fs_b = free_space(b, src_points, src_tree, FREE_SPACE_VOXELS * vs)
    da = (0.0, 0) if descriptors is None else descriptor_agreement(transform, src_superpoints, descriptors)
    return {"fitness": float(fitness), "sharpness": on / near if near else 0.0,
            "support": float(support) / max(1, num_hypotheses),
            "log_inliers": float(np.log1p(mask.sum())), "log_mutual_inliers": float(np.log1p((mask & mutual).sum())),
            "inlier_extent": inlier_extent(inl_pts),
            "free_space": max(fs_a[0], fs_b[0]), "free_space_share": max(fs_a[1], fs_b[1]),
            "descriptor_agreement": da[0], "log_descriptor_agreeing": float(np.log1p(da[1]))}


def _sigmoid(z: NDArray[np.float64]) -> NDArray[np.float64]:
    return 1.0 / (1.0 + np.exp(-np.clip(z, -40, 40)))


def fit_logistic(x: NDArray[np.float64], y: NDArray[np.float64], l2: float = 1e-2, iterations: int = 100
                 ) -> tuple[NDArray[np.float64], float]:
    """L2-regularised logistic regression by Newton's method: x (n, d) standardised, y (n,) in {0, 1}."""
    n, d = x.shape
    a = np.concatenate([x, np.ones((n, 1))], axis=1)
    w = np.zeros(d + 1)
    reg = np.full(d + 1, l2)
    reg[-1] = 0.0                                                          # no penalty on the bias
    for _ in range(iterations):
        p = _sigmoid(a @ w)
        g = a.T @ (p - y) / n + reg * w
        h = (a * (p * (1 - p))[:, None]).T @ a / n + np.diag(reg) + 1e-9 * np.eye(d + 1)
        step = np.linalg.solve(h, g)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    return w[:-1], float(w[-1])


def _fit_standardised(x: F64, y: F64, l2: float) -> tuple[F64, F64, F64, float]:
    mu, sd = x.mean(0), x.std(0) + 1e-9
    w, b = fit_logistic((x - mu) / sd, y, l2)
    return mu, sd, w, b


def out_of_fold_logits(x: F64, y: F64, groups: Sequence[Any], folds: int = 5, l2: float = 1e-2, seed: int = 0) -> F64:
    """Logit of every row from a logistic fit on the other folds; rows of one group (a scene) share a fold."""
    keys = sorted(set(groups), key=str)
    order = np.random.default_rng(seed).permutation(len(keys))
    fold_of = {keys[i]: r % folds for r, i in enumerate(order)}
    fold = np.array([fold_of[g] for g in groups])
    z = np.zeros(len(y))
    for k in range(folds):
        test = fold == k
        if not test.any():
            continue
        if len(np.unique(y[~test])) < 2:                                   # a fold with one class left: no fit
            z[test] = 0.0
            continue
        mu, sd, w, b = _fit_standardised(x[~test], y[~test], l2)
        z[test] = (x[test] - mu) / sd @ w + b
    return z


def feature_matrix(rows: Sequence[dict[str, float]], names: Sequence[str] = FEATURES) -> F64:
    """trust_features dicts -> (n, len(names)) raw feature matrix, in ``names`` order (default FEATURES)."""
    return np.array([[r[k] for k in names] for r in rows], dtype=np.float64)


def out_of_fold_confidence(x: NDArray[np.float64], y: NDArray[np.float64], groups: Sequence[Any], folds: int,
                           l2: float) -> tuple[F64, tuple[float, float]]:
    """Raw features (n, d), labels -> (Platt-scaled out-of-fold confidences (n,), Platt (a, c)): what
    Calibration.fit reads its thresholds and cross-validated figures from."""
    z = out_of_fold_logits(x, y, groups, folds, l2)
    pa, pc = fit_logistic(z[:, None], y, l2=0.0)
    return _sigmoid(pa[0] * z + pc), (float(pa[0]), float(pc))


def choose_thresholds(conf: F64, y: NDArray[np.bool_], max_failed_correct: float = 0.03, ok_precision: float = 0.95
                      ) -> dict[str, float]:
    """failed: the highest value that marks at most ``max_failed_correct`` of the correct results failed;
    ok: the lowest value at and above which at least ``ok_precision`` of the results are correct (1.0 if there
    is none; never below failed)."""
    c_ok = np.sort(conf[y])
    t_fail = float(c_ok[int(np.floor(max_failed_correct * len(c_ok)))]) if len(c_ok) else 0.5
    order = np.argsort(-conf, kind="stable")
    c_sorted, precision = conf[order], np.cumsum(y[order]) / np.arange(1, len(conf) + 1)
    last = np.r_[c_sorted[1:] != c_sorted[:-1], True]                     # the last row of each run of ties
    good = np.flatnonzero(last & (precision >= ok_precision))
    t_ok = float(c_sorted[good[-1]]) if len(good) else 1.0
    return {"failed": _floor6(t_fail), "ok": _floor6(max(t_ok, t_fail))}


def _floor6(t: float) -> float:
    """Rounded down to 6 decimals, so the row a threshold was read off stays on its side (not failed / ok)."""
    return float(np.floor(t * 1e6) / 1e6)


@dataclass
class Calibration:
    features: list[str]
    mean: list[float]
    std: list[float]
    weights: list[float]
    bias: float
    thresholds: dict[str, float]                 # {"failed": t_f, "ok": t_ok}
    meta: dict[str, Any] = field(default_factory=dict)
    platt: list[float] = field(default_factory=lambda: [1.0, 0.0])   # [a, c]: confidence = sigmoid(a * logit + c)

    def logit(self, feats: dict[str, float]) -> float:
        x = (np.array([feats[k] for k in self.features]) - np.array(self.mean)) / np.array(self.std)
        return float(x @ np.array(self.weights) + self.bias)

    def confidence(self, feats: dict[str, float]) -> float:
        a, c = self.platt
        return float(_sigmoid(np.array([a * self.logit(feats) + c]))[0])

    def contributions(self, feats: dict[str, float]) -> dict[str, float]:
        """Each feature's share of a * logit (the Platt-scaled logit, without the constant terms): how far it moves
        this answer's confidence from that of an average calibration answer, in logit units."""
        x = (np.array([feats[k] for k in self.features]) - np.array(self.mean)) / np.array(self.std)
        return {k: float(v) for k, v in zip(self.features, self.platt[0] * x * np.array(self.weights))}

    def reasons(self, feats: dict[str, float], top: int = 3, min_effect: float = 0.5) -> list[dict[str, Any]]:
        """Up to ``top`` features that lower the confidence by more than ``min_effect`` logits, largest first:
        [{"feature", "value", "effect" (logit, < 0), "why"}]; only features whose weight has its natural sign
        (see REASONS)."""
        out, said = [], set()
        contrib = self.contributions(feats)
        for k, w in sorted(zip(self.features, self.weights), key=lambda kw: contrib[kw[0]]):
            sign, why = REASONS.get(k, (0, ""))
            if contrib[k] < -min_effect and sign != 0 and np.sign(w) == sign and why not in said:
                said.add(why)                           # free_space and free_space_share say the same thing
                out.append({"feature": k, "value": round(float(feats[k]), 6), "effect": round(contrib[k], 3),
                            "why": why})
        return out[:top]

    def status(self, confidence: float) -> str:
        if confidence >= self.thresholds["ok"]:
            return "ok"
        return "failed" if confidence < self.thresholds["failed"] else "uncertain"

    @classmethod
    def fit(cls, rows: Sequence[dict[str, float]], correct: Sequence[bool], meta: dict[str, Any],
            groups: Sequence[Any] | None = None, folds: int = 5, l2: float = 1e-2,
            max_failed_correct: float = 0.03, ok_precision: float = 0.95,
            names: Sequence[str] = FEATURES) -> "Calibration":
        """Fit on training pairs: the logistic regression on all rows; Platt scaling (a, c) on the out-of-fold
        logits (``folds`` folds, rows of one of ``groups``, e.g. a scene, kept together; default: every row its
        own group), and the thresholds (choose_thresholds) on the out-of-fold confidences, so that neither
        is tuned on the in-sample fit, which is more confident than it will be on new pairs.
        ``meta["cross_validated"]`` records the out-of-fold AUROC, ECE and failed rates. ``names``: the features
        (FEATURES, the only ones ``load`` accepts; others for studies, bench/second_look_rows.py)."""
        x = feature_matrix(rows, names)
        y = np.asarray(correct, dtype=np.float64)
        groups = list(range(len(rows))) if groups is None else list(groups)
        mu, sd, w, b = _fit_standardised(x, y, l2)
        conf, (pa, pc) = out_of_fold_confidence(x, y, groups, folds, l2)
        yb = y.astype(bool)
        th = choose_thresholds(conf, yb, max_failed_correct, ok_precision)
        ece, _ = reliability(conf, yb)
        meta = {**meta, "l2": l2, "folds": folds, "cross_validated": {
            "auroc": auroc(conf, yb), "ece": ece,
            "failed_rate_correct": float(np.mean(conf[yb] < th["failed"])) if yb.any() else None,
            "failed_rate_wrong": float(np.mean(conf[~yb] < th["failed"])) if (~yb).any() else None}}
        return cls(list(names), mu.tolist(), sd.tolist(), w.tolist(), b, th, meta, [pa, pc])

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(asdict(self), indent=1) + "\n")

    @classmethod
    def load(cls, path: Path) -> "Calibration":
        d = json.loads(path.read_text())
        if list(d["features"]) != list(FEATURES):
            raise ValueError(f"{path}: calibration features {d['features']} != {list(FEATURES)}")
        return cls(**d)


def auroc(scores: Sequence[float], labels: Sequence[bool]) -> float:
    """Area under the ROC curve (ties count half): probability a random positive outscores a random negative."""
    s, y = np.asarray(scores, np.float64), np.asarray(labels, bool)
    pos, neg = s[y], s[~y]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    order = np.argsort(np.concatenate([pos, neg]), kind="mergesort")
    ranks = np.empty(len(order))
    allv = np.concatenate([pos, neg])[order]
    i = 0
    while i < len(allv):                                                   # average ranks over ties
        j = i
        while j + 1 < len(allv) and allv[j + 1] == allv[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2.0 + 1.0
        i = j + 1
    return float((ranks[:len(pos)].sum() - len(pos) * (len(pos) + 1) / 2.0) / (len(pos) * len(neg)))


def reliability(conf: Sequence[float], labels: Sequence[bool], bins: int = 10) -> tuple[float, list[dict[str, float]]]:
    """Expected calibration error over equal-width bins, and the per-bin table (mean confidence, accuracy, n)."""
    c, y = np.asarray(conf, np.float64), np.asarray(labels, np.float64)
    edges = np.linspace(0, 1, bins + 1)
    table, ece = [], 0.0
    for k in range(bins):
        sel = (c >= edges[k]) & ((c < edges[k + 1]) if k < bins - 1 else (c <= 1.0))
        if sel.any():
            table.append({"lo": float(edges[k]), "hi": float(edges[k + 1]), "confidence": float(c[sel].mean()),
                          "accuracy": float(y[sel].mean()), "n": int(sel.sum())})
            ece += sel.mean() * abs(c[sel].mean() - y[sel].mean())
    return float(ece), table
