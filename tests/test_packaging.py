"""Packaging: the service extra never depends on torch; the committed artifacts stay small."""
from __future__ import annotations

import tomllib

from tests.conftest import ROOT


def test_service_extra_has_no_torch():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = meta["optional-dependencies"]
    assert not meta["dependencies"], "the base install must stay empty (the service image installs [service])"
    for dep in extras["service"] + extras["test"]:
        assert "torch" not in dep.lower() and "onnx>=" not in dep.lower(), dep
    assert any(d.startswith("torch==2.13.0") for d in extras["train"]), "train must pin the CPU wheel torch==2.13.0"


def test_committed_artifacts_are_small():
    for path in list((ROOT / "artifacts").rglob("*")) + list((ROOT / "models" / "checkpoints").rglob("*")):
        if path.is_file():
            assert path.stat().st_size < 25 * 1024 * 1024, f"{path} is over 25 MB"
