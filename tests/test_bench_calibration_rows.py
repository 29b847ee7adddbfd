"""bench/calibration_rows.py's arithmetic on made-up rows (no pipeline)."""
from __future__ import annotations

import numpy as np

from bench.calibration_rows import evaluate, support_k
from service.pipeline.trust import FEATURES


def test_support_k_tells_escalated_answers_by_their_eighths():
    assert [support_k(s) for s in (0.125, 0.25, 0.375, 0.5, 1 / 3, 2 / 3, 1.0)] == \
        ["8", "8", "8", "8", "3", "3", "either"]


def test_evaluate_separates_informative_rows():
    rng = np.random.default_rng(0)
    rows = []
    for i in range(400):
        good = i % 3 != 0
        rows.append({"name": f"scene{i // 3}" + ("" if i % 5 else f"-vs-scene{1000 + i}"), "correct": good,
                     "overlapping": bool(i % 5),
                     "features": {k: float(rng.normal(1.0 if good else -1.0)) for k in FEATURES}})
    res, failed = evaluate(rows, tuple(FEATURES), 0.05, 5, 1e-2)
    assert res["auroc"] > 0.95 and res["correct_failed"] <= 0.06 and failed.dtype == bool and len(failed) == 400
