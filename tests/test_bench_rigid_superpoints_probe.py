"""bench/rigid_superpoints_probe.py's pieces without a model: variant parsing and the second-look summary."""
from __future__ import annotations

import pytest

from bench.rigid_superpoints_probe import parse_variant, second_look, summarise


def _r(ok, status, conf, t=1.0):
    return {"ok": ok, "status": status, "confidence": conf, "time_s": t}


def test_parse_variant():
    assert parse_variant("0.125:768") == (0.125, 768, False)
    assert parse_variant("0.125:512:swap") == (0.125, 512, True)
    for bad in ("0.125", "0.125:512:flip", "a:512"):
        with pytest.raises(ValueError):
            parse_variant(bad)


def test_second_look_replaces_only_answers_that_are_not_ok_and_only_by_a_higher_confidence():
    rows = [{"a": _r(False, "failed", 0.2), "b": _r(True, "ok", 0.9, 2.0)},      # rescued
            {"a": _r(True, "uncertain", 0.5), "b": _r(False, "ok", 0.4, 2.0)},   # B less confident: A kept
            {"a": _r(True, "ok", 0.3), "b": _r(False, "ok", 0.99, 2.0)},         # A ok: B never runs
            {"a": _r(False, "failed", None), "b": _r(False, "failed", None)}]    # no calibration: A kept
    s = second_look(rows, "a", "b")
    assert s["recall"] == 0.75 and s["second_look_share"] == 0.75
    assert s["median_time_s"] == 2.5                                            # 3, 3, 1, 2


def test_summary_reports_each_variant_every_ordered_pair_and_the_oracle():
    rows = [{"a": _r(False, "failed", 0.2), "b": _r(True, "ok", 0.9)},
            {"a": _r(True, "ok", 0.9), "b": _r(False, "failed", 0.1)}]
    s = summarise(rows, ["a", "b"])
    assert s["pairs"] == 2 and s["a"]["recall"] == 0.5 and s["b"]["recall"] == 0.5
    assert set(s["then"]) == {"a then b", "b then a"} and s["oracle_any"] == 1.0
    assert s["then"]["a then b"]["recall"] == 1.0 and s["then"]["b then a"]["recall"] == 1.0
