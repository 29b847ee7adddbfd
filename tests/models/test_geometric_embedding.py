"""Tier 1 (torch): the pairwise geometric embedding is rotation-invariant; only the signed one sees a mirror."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from models.layers import GeometricEmbedding  # noqa: E402
from tests.conftest import random_rigid  # noqa: E402


@pytest.mark.parametrize("signed", [False, True])
def test_embedding_is_rotation_invariant_and_signed_one_sees_a_mirror(signed):
    rng = np.random.default_rng(4)
    torch.manual_seed(0)
    geo = GeometricEmbedding(8, 4, 0.2, signed=signed).eval()
    pos = torch.from_numpy(rng.normal(size=(20, 3))).float()
    nrm = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(20, 3))).float(), dim=1)
    r = torch.from_numpy(random_rigid(rng)[:3, :3]).float()
    mirror = torch.diag(torch.tensor([-1.0, 1.0, 1.0]))
    with torch.no_grad():
        e = geo(pos, nrm)
        torch.testing.assert_close(geo(pos @ r.T, nrm @ r.T), e, atol=1e-4, rtol=1e-4)
        gap = (geo(pos @ mirror, nrm @ mirror) - e).abs().max().item()
    assert (gap > 1e-3) if signed else (gap < 1e-4), gap


def test_unsigned_embedding_ignores_normal_signs_signed_one_does_not():
    rng = np.random.default_rng(5)
    torch.manual_seed(0)
    pos = torch.from_numpy(rng.normal(size=(12, 3))).float()
    nrm = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(12, 3))).float(), dim=1)
    flip = torch.where(torch.rand(12, 1) < 0.5, -1.0, 1.0)
    for signed in (False, True):
        geo = GeometricEmbedding(8, 4, 0.2, signed=signed).eval()
        with torch.no_grad():
            gap = (geo(pos, nrm * flip) - geo(pos, nrm)).abs().max().item()
        assert (gap > 1e-3) if signed else (gap < 1e-6), (signed, gap)


def test_warm_start_across_feature_sets_copies_all_but_the_input_layers():
    import dataclasses

    from models.config import tiny_config, with_features
    from models.model import DiffReg
    from models.train import warm_start

    torch.manual_seed(1)
    ppf = DiffReg(tiny_config())
    torch.manual_seed(2)
    oriented = DiffReg(with_features(tiny_config(), "oriented"))
    skipped = warm_start(oriented, ppf.state_dict())
    assert skipped == ["backbone.encoder.local.0.weight", "backbone.geo.mlp.0.weight"]
    own, src = oriented.state_dict(), ppf.state_dict()
    assert all(torch.equal(own[k], src[k]) for k in own if k not in skipped)
    other = DiffReg(dataclasses.replace(tiny_config(), backbone=dataclasses.replace(
        tiny_config().backbone, blocks=("self",))))
    with pytest.raises(ValueError, match="does not fit"):
        warm_start(oriented, other.state_dict())


def test_with_features_sets_the_preprocessing_and_the_point_encoder_of_every_config():
    from models.config import I2CConfig, nonrigid_config, tiny_i2c_config, with_features
    from models.i2c import DiffRegI2C

    for cfg in (nonrigid_config(), tiny_i2c_config()):
        o = with_features(cfg, "oriented")
        enc = o.point if isinstance(o, I2CConfig) else o.backbone
        assert o.preprocess.features == "oriented" and enc.patch_feat_dim == 9 and enc.rel_signed
        back = with_features(o, "ppf")
        assert back == cfg                                  # the default set is "ppf", unsigned, 7 features
    model = DiffRegI2C(with_features(tiny_i2c_config(), "oriented"))
    assert model.backbone.encoder.local[0].in_features == 9 and model.backbone.geo.signed
    with pytest.raises(ValueError, match="unknown feature set"):
        with_features(nonrigid_config(), "shot")
