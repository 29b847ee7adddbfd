"""models.config.with_overrides and models.train --set: model-size experiments from the command line."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from models.config import DiffRegConfig, nonrigid_config, with_features, with_overrides

ROOT = Path(__file__).resolve().parents[2]


def test_overrides_change_only_the_named_values() -> None:
    base = with_features(nonrigid_config(), "oriented")
    cfg = with_overrides(base, ["backbone.feat_dim=144", "denoiser.feat_dim=144", "backbone.hidden_dim=96",
                                'backbone.blocks=["self","cross","self","cross","self","cross"]'])
    assert cfg.backbone.feat_dim == 144 and cfg.denoiser.feat_dim == 144 and cfg.backbone.hidden_dim == 96
    assert cfg.backbone.blocks == ("self", "cross") * 3                     # a JSON list becomes the tuple
    assert cfg.backbone.patch_feat_dim == 9 and cfg.backbone.rel_signed     # the feature set is kept
    untouched = with_overrides(cfg, ["backbone.feat_dim=96", "denoiser.feat_dim=96", "backbone.hidden_dim=64",
                                     'backbone.blocks=["self","cross","self","cross"]'])
    assert untouched == base
    assert with_overrides(DiffRegConfig(), ["matching.noise=deformable"]).matching.noise == "deformable"  # a string


@pytest.mark.parametrize("item, message", [
    ("backbone.feat_dim", "SECTION.KEY=VALUE"),
    ("feat_dim=144", "SECTION.KEY=VALUE"),
    ("backbone.width=144", "no config key backbone.width"),
    ("nosuch.feat_dim=1", "no config key nosuch.feat_dim"),
    ("version.x=1", "no config key version.x"),                 # a top-level value is not a section
    ("backbone.feat_dim=big", "takes a number"),
    ("backbone.feat_dim=true", "takes a number"),
    ("backbone.blocks=self", "takes a JSON list"),
])
def test_bad_overrides_are_named(item: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        with_overrides(DiffRegConfig(), [item])


@pytest.mark.parametrize("sets, message", [
    (["preprocess.patch_k=16"], "preprocess"),                        # the cache holds preprocessed data
    (["backbone.patch_feat_dim=9"], "use --features"),                 # it must agree with the feature set
    (["backbone.rel_signed=true"], "use --features"),
    (["backbone.feat_dim=144"], "feat_dim must match"),               # the model's own check, before any data
    (["backbone.hidden_dim=x"], "takes a number"),
])
def test_train_refuses_bad_sets_before_any_work(tmp_path: Path, sets: list[str], message: str) -> None:
    cmd = [sys.executable, "-m", "models.train", "--tiny", "--name", f"sets-{tmp_path.name}", "--steps", "1",
           "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out")]
    for s in sets:
        cmd += ["--set", s]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and message in r.stderr
    assert not (tmp_path / "cache").exists() and not (ROOT / "runs" / f"sets-{tmp_path.name}").exists()


def test_refused_keys_name_their_reason() -> None:
    refused = {"preprocess": "cached", "backbone.rel_signed": "use --features"}
    for item, reason in [("preprocess.patch_k=16", "cached"), ("backbone.rel_signed=true", "use --features")]:
        with pytest.raises(ValueError, match=f"not allowed: {reason}"):
            with_overrides(DiffRegConfig(), [item], refused)
    assert with_overrides(DiffRegConfig(), ["backbone.hidden_dim=32"], refused).backbone.hidden_dim == 32
