"""Is the answer right? Features the model knows, a logistic calibration fit on training pairs, a status.

    features (per request):  fitness after ICP, fitness of the best coarse hypothesis, share of the K
        hypotheses that agree with it, ambiguity, its RANSAC inlier ratio and log inlier count, the Sinkhorn
        mass outside the dustbin, ICP inlier RMSE relative to the voxel size
    confidence = sigmoid(w . standardised(features) + b)      (fit by export/calibrate.py; calibration.json)
    status     = "ok" if confidence >= thresholds.ok, "failed" if < thresholds.failed, else "uncertain"

"correct" means RRE < 15 deg and RTE < 0.3 m (the benchmark criterion). The calibration is fit on pairs
from the training seed range only (never the held-out test seeds); bench/trust.py measures it on held-out
pairs. Pure NumPy; no I/O except Calibration.load / save.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

FEATURES = ("fitness", "best_score", "support", "ambiguity", "inlier_ratio", "log_inliers", "matched_mass",
            "rmse_rel")


def trust_features(fitness: float, inlier_rmse: float, voxel: float, best_score: float, support: int,
                   num_hypotheses: int, ambiguity: float, inlier_ratio: float, num_inliers: int,
                   matched_mass: float) -> dict[str, float]:
    return {"fitness": float(fitness), "best_score": float(best_score),
            "support": float(support) / max(1, num_hypotheses), "ambiguity": float(ambiguity),
            "inlier_ratio": float(inlier_ratio), "log_inliers": float(np.log1p(num_inliers)),
            "matched_mass": float(matched_mass), "rmse_rel": float(inlier_rmse) / max(voxel, 1e-9)}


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


@dataclass
class Calibration:
    features: list[str]
    mean: list[float]
    std: list[float]
    weights: list[float]
    bias: float
    thresholds: dict[str, float]                 # {"failed": t_f, "ok": t_ok}
    meta: dict[str, Any] = field(default_factory=dict)

    def confidence(self, feats: dict[str, float]) -> float:
        x = (np.array([feats[k] for k in self.features]) - np.array(self.mean)) / np.array(self.std)
        return float(_sigmoid(np.array([x @ np.array(self.weights) + self.bias]))[0])

    def status(self, confidence: float) -> str:
        if confidence >= self.thresholds["ok"]:
            return "ok"
        return "failed" if confidence < self.thresholds["failed"] else "uncertain"

    @classmethod
    def fit(cls, rows: Sequence[dict[str, float]], correct: Sequence[bool], meta: dict[str, Any],
            max_failed_correct: float = 0.03, ok_precision: float = 0.95) -> "Calibration":
        """Fit on training pairs. thresholds.failed: the highest value that marks at most
        ``max_failed_correct`` of the correct results failed; thresholds.ok: the lowest value above which
        at least ``ok_precision`` of the results are correct (never below thresholds.failed)."""
        x = np.array([[r[k] for k in FEATURES] for r in rows], dtype=np.float64)
        y = np.asarray(correct, dtype=np.float64)
        mu, sd = x.mean(0), x.std(0) + 1e-9
        w, b = fit_logistic((x - mu) / sd, y)
        cal = cls(list(FEATURES), mu.tolist(), sd.tolist(), w.tolist(), b, {"failed": 0.0, "ok": 1.0}, meta)
        conf = np.array([cal.confidence(r) for r in rows])
        c_ok = np.sort(conf[y == 1])
        t_fail = float(c_ok[int(np.floor(max_failed_correct * len(c_ok)))]) if len(c_ok) else 0.5
        t_ok = 1.0
        for t in np.sort(np.unique(conf))[::-1]:
            sel = conf >= t
            if y[sel].mean() >= ok_precision:
                t_ok = float(t)
            else:
                break
        cal.thresholds = {"failed": round(t_fail, 6), "ok": round(max(t_ok, t_fail), 6)}
        return cal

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
