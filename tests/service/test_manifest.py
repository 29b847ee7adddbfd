"""Contract at load time: tampered graphs, metadata or manifests stop the service from becoming ready."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from service.errors import ModelContractError
from service.pipeline import RegistrationPipeline


@pytest.fixture
def copy(golden_dir: Path, tmp_path: Path) -> Path:
    d = tmp_path / "m"
    shutil.copytree(golden_dir, d)
    return d


def test_golden_loads(golden_dir):
    p = RegistrationPipeline.load(golden_dir, threads=1)
    assert p.manifest.model_name == "diffreg-pc2pc-tiny"


def test_hash_mismatch(copy):
    with (copy / "denoiser.onnx").open("ab") as f:
        f.write(b"\0")
    with pytest.raises(ModelContractError, match="sha256"):
        RegistrationPipeline.load(copy)


def test_missing_graph(copy):
    (copy / "backbone.onnx").unlink()
    with pytest.raises(ModelContractError, match="cannot read"):
        RegistrationPipeline.load(copy)


def test_missing_manifest(copy):
    (copy / "manifest.json").unlink()
    with pytest.raises(ModelContractError, match="no manifest"):
        RegistrationPipeline.load(copy)


def test_corrupt_manifest(copy):
    (copy / "manifest.json").write_text("{not json")
    with pytest.raises(ModelContractError, match="unreadable"):
        RegistrationPipeline.load(copy)


def _edit(copy: Path, fn) -> None:
    m = json.loads((copy / "manifest.json").read_text())
    fn(m)
    (copy / "manifest.json").write_text(json.dumps(m))


def test_config_differs_from_graph_metadata(copy):
    _edit(copy, lambda m: m["config"]["matching"].update(noise_scale=9.0))
    with pytest.raises(ModelContractError, match="diffreg.config"):
        RegistrationPipeline.load(copy)


def test_io_names_differ(copy):
    _edit(copy, lambda m: m["graphs"]["denoiser"]["inputs"][0].update(name="x_noisy"))
    with pytest.raises(ModelContractError, match="inputs"):
        RegistrationPipeline.load(copy)


def test_io_dtype_differs(copy):
    _edit(copy, lambda m: m["graphs"]["denoiser"]["inputs"][1].update(dtype="int64"))
    with pytest.raises(ModelContractError, match="inputs"):
        RegistrationPipeline.load(copy)


def test_bad_schedule(copy):
    _edit(copy, lambda m: m["schedule"].update(timesteps=[0, 500, 999]))
    with pytest.raises(ModelContractError, match="schedule"):
        RegistrationPipeline.load(copy)


def test_unsupported_format_version(copy):
    _edit(copy, lambda m: m.update(format_version=99))
    with pytest.raises(ModelContractError, match="format_version"):
        RegistrationPipeline.load(copy)


def test_corrupt_graph_bytes_with_matching_hash(copy):
    import hashlib
    (copy / "backbone.onnx").write_bytes(b"garbage" * 100)
    digest = hashlib.sha256((copy / "backbone.onnx").read_bytes()).hexdigest()
    _edit(copy, lambda m: m["graphs"]["backbone"].update(sha256=digest))
    with pytest.raises(ModelContractError, match="cannot load"):
        RegistrationPipeline.load(copy)


def test_unknown_icp_method(copy):
    _edit(copy, lambda m: m["config"]["pose"].update(icp_method="gicp"))
    with pytest.raises(ModelContractError, match="icp_method 'gicp'"):
        RegistrationPipeline.load(copy)
