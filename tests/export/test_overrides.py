"""export --set: service-side overrides of a checkpoint's config (tier 3, the manifest contract's input)."""
from __future__ import annotations

import pytest

pytest.importorskip("torch")

from export.export_onnx import apply_overrides  # noqa: E402
from models.config import nonrigid_config  # noqa: E402


def test_overrides_parse_booleans_numbers_and_the_version():
    cfg = apply_overrides(nonrigid_config(), ["flow.refine=false", "flow.consistency=True", "flow.match_threshold=0.2",
                                              "diffusion.num_inference_steps=3", "version=9.8.7"])
    assert cfg.flow.refine is False and cfg.flow.consistency is True      # bool("false") would be True
    assert cfg.flow.match_threshold == 0.2 and cfg.diffusion.num_inference_steps == 3 and cfg.version == "9.8.7"
    assert cfg.backbone == nonrigid_config().backbone                       # graphs untouched


@pytest.mark.parametrize("item", ["backbone.hidden_dim=32", "flow.nope=1", "flow.refine=maybe", "model_name=x"])
def test_overrides_refuse_what_is_not_service_side(item):
    with pytest.raises(SystemExit):
        apply_overrides(nonrigid_config(), [item])
