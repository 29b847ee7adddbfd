"""bench/second_look_rows.py's replay of the second look's decision and its report fit, on made-up rows."""
from __future__ import annotations

import numpy as np

from bench.second_look_rows import FEATURES, LOOK_FEATURES, replay, study


def _look(conf: float, correct: bool, rot: float = 0.0, feats: float = 0.0) -> dict:
    return {"features": {k: feats for k in FEATURES}, "confidence": conf, "status": "failed", "correct": correct,
            "rot_to_first_deg": rot, "move_to_first_m": 0.0}


def test_replay_takes_the_second_pass_only_past_the_margin():
    row = {"looks": [_look(0.2, False), _look(0.35, True, rot=90.0)]}
    taken = replay(row, 0.0)
    assert taken["correct"] and taken["features"]["taken"] == 1.0
    assert taken["features"]["other_confidence"] == 0.2 and taken["features"]["disagree"] == 1.0
    kept = replay(row, 0.2)                                    # 0.35 does not beat 0.2 + 0.2
    assert not kept["correct"] and kept["features"]["taken"] == 0.0 and kept["features"]["other_confidence"] == 0.35
    alone = replay({"looks": [_look(0.9, True)]}, 0.0)         # an ok first answer: no second pass
    assert alone["features"] == {**{k: 0.0 for k in FEATURES}, "taken": 0.0, "other_confidence": 0.9, "disagree": 0.0}
    tie = replay({"looks": [_look(0.3, True), _look(0.3, False, rot=1.0)]}, 0.0)
    assert tie["correct"] and tie["features"]["disagree"] == 0.0     # a tie keeps the first, as the pipeline


def test_study_fits_on_training_rows_and_judges_held_out_ones():
    rng = np.random.default_rng(0)

    def rows(n: int, first: int) -> list[dict]:
        out = []
        for i in range(n):
            overlapping, good = i % 5 != 0, i % 5 != 0 and i % 2 == 0
            f = float(rng.normal(1.5 if good else -1.5))
            out.append({"name": f"scene{first + i // 3}" + ("" if overlapping else f"-vs-scene{first + 1 + i // 3}"),
                        "overlapping": overlapping, "looks": [_look(0.1, good, feats=f)]})
        return out
    res = study(rows(300, 0), rows(200, 10_000), 0.0, FEATURES + LOOK_FEATURES, 0.05, 5, 1e-2)
    assert res["training_out_of_fold"]["auroc"] > 0.9 and res["held_out"]["auroc"] > 0.9
    assert res["training_out_of_fold"]["failed_rate_correct"] <= 0.06
    assert res["held_out"]["failed_rate_non_overlapping"] > 0.8 and res["held_out"]["second_pass_answers"] == 0
