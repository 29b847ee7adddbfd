"""bench/i2c_overlap_breakdown.py: recall per overlap bin from results files, and no mixing of models."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from bench.i2c_overlap_breakdown import breakdown

ROOT = Path(__file__).resolve().parents[1]


def results(pairs, version="0.2.1"):
    return {"per_pair": {"synthetic_640x480": [
        {"name": f"v{i}", "overlap": o, "diffreg_rgb_matching": {"rmse": r}} for i, (o, r) in enumerate(pairs)]
        + [{"name": "no_route", "overlap": 0.8}]},                       # route not run: not counted
        "meta": {"i2c_model": {"model_name": "diffreg-i2c", "version": version}}}


def test_bins_count_right_views_and_close_the_last_bin():
    rows = breakdown([results([(0.1, 0.05), (0.3, 0.2), (0.49, 0.01), (1.0, 0.09), (0.7, 0.1)])])
    assert [r["views"] for r in rows] == [1, 2, 0, 2]
    assert [r["right"] for r in rows] == [1, 1, 0, 1]                 # RMSE 0.1 itself is not right
    assert rows[2]["recall"] is None and rows[1]["recall"] == 0.5


def test_files_of_different_models_are_refused(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(results([(0.5, 0.0)])))
    b.write_text(json.dumps(results([(0.5, 0.0)], "0.2.0")))
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "i2c_overlap_breakdown.py"), "--results", str(a),
                        "--results", str(b), "--out", str(tmp_path / "o.json")], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "different i2c models" in r.stderr
