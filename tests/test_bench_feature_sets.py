"""bench/feature_sets.py lines up arms from other commands' files: the served row, the curve, the committed JSON."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.feature_sets import DEFAULT_ARMS, RES, arm_summary, served_row


def _tuning(ir: float) -> dict:
    split = {"ir": ir, "nfmr": ir / 2, "acc_s": 0.1, "acc_r": 0.2, "num_correspondences": 10.0}
    rows = [{"consistency": c, "refine": r, "match_threshold": t, "4dmatch": dict(split, ir=ir + 0.01 * k),
             "4dlomatch": split}
            for k, (c, r, t) in enumerate([(False, False, 0.05), (True, True, 0.1), (True, True, 0.05),
                                           (True, False, 0.05)])]
    return {"rows": rows, "model": "m 0", "command": "c", "pairs_per_split": 3}


def test_served_row_is_consistency_and_refinement_at_the_lowest_threshold():
    row = served_row(_tuning(0.3))
    assert row["consistency"] and row["refine"] and row["match_threshold"] == 0.05
    with pytest.raises(SystemExit):
        served_row({"rows": [r for r in _tuning(0.3)["rows"] if not r["refine"]]})


def test_arm_summary_reads_the_training_log_and_the_tuning_file(tmp_path: Path):
    log = tmp_path / "log.jsonl"
    log.write_text("\n".join(json.dumps(r) for r in [
        {"step": 50, "lr": 1e-3, "l_nce": 5.0, "l_single": 1.2, "l_diff": 1.3},
        {"step": 100, "lr": 1e-3, "l_nce": 4.5, "l_single": 1.1, "l_diff": 1.2},
        {"step": 100, "val": {"ir": 0.2, "median_correspondences": 3.0}}]) + "\n")
    tun = tmp_path / "t.json"
    tun.write_text(json.dumps(_tuning(0.3)))
    s = arm_summary("a", log, tun)
    assert s["steps"] == 100 and [c["l_nce"] for c in s["curve"]] == [5.0, 4.5]
    assert s["validation"] == [{"step": 100, "ir": 0.2, "median_correspondences": 3.0}]
    assert s["served"]["4dmatch"]["ir"] == pytest.approx(0.32)
    later = arm_summary("b", log, tun, prior_steps=3000)          # a continued run: steps count the earlier run
    assert later["steps"] == 3100 and [c["step"] for c in later["curve"]] == [3050, 3100]


def test_committed_summary_matches_its_source_files():
    committed = json.loads((RES / "feature_sets.json").read_text())
    assert [a["arm"] for a in committed["arms"]][:len(DEFAULT_ARMS)] == [a[0] for a in DEFAULT_ARMS]
    for arm in committed["arms"]:
        root = RES.parents[1]
        again = arm_summary(arm["arm"], root / arm["train_log"], root / arm["tuning_file"], arm["prior_steps"])
        assert again["served"] == arm["served"] and again["curve"] == arm["curve"]
