"""bench/common.py: every results file records the package versions its figures came from."""
from __future__ import annotations

import json
from importlib import metadata

from bench.common import package_versions, write_results


def test_results_meta_records_the_installed_packages(tmp_path):
    got = package_versions()
    assert got["numpy"] == metadata.version("numpy") and "onnxruntime" in got
    out = tmp_path / "r.json"
    write_results({"summary": {}, "meta": {"command": "x"}}, out)
    meta = json.loads(out.read_text())["meta"]
    assert meta["packages"] == got and meta["command"] == "x"
    write_results({"meta": {"packages": {"numpy": "kept"}}}, out)     # a file's own record is not overwritten
    assert json.loads(out.read_text())["meta"]["packages"] == {"numpy": "kept"}
    write_results({"rows": []}, out)                                  # no meta: nothing added
    assert json.loads(out.read_text()) == {"rows": []}
