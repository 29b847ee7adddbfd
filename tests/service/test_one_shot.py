"""The one-shot plan of bench/one_shot.py (the denoiser ablation): NumPy unit and the pipelines' switches."""
from __future__ import annotations

import numpy as np

from service.pipeline import ONE_SHOT_CHAIN, RegistrationPipeline, one_shot_plan
from service.pipeline.nonrigid import NonRigidPipeline
from tests.conftest import GOLDEN, GOLDEN_NONRIGID


def test_one_shot_plan_is_a_dual_softmax_of_cosines(rng):
    a = rng.normal(size=(20, 8))
    perm = rng.permutation(20)
    b = 3.0 * a[perm]                                  # scaled copies: cosine similarity ignores the norm
    p = one_shot_plan(a, b, 0.02)
    assert p.shape == (20, 20) and p.dtype == np.float32 and (p >= 0).all() and (p <= 1 + 1e-6).all()
    assert (p.argmax(1) == np.argsort(perm)).all()     # each row's maximum is its own copy
    hot = one_shot_plan(a, b, 1.0)                     # a higher temperature: a flatter plan
    assert hot.max() < p.max()


def test_rigid_switch_adds_or_replaces_the_chains():
    case = np.load(GOLDEN / "case_000.npz")
    pipe = RegistrationPipeline.load(GOLDEN, threads=1)
    served = pipe.register(case["src"], case["ref"], num_hypotheses=2, escalate_to=None)
    pipe.one_shot = "pooled"
    pooled = pipe.register(case["src"], case["ref"], num_hypotheses=2, escalate_to=None)
    pipe.one_shot = "only"
    only = pipe.register(case["src"], case["ref"], num_hypotheses=1, escalate_to=None)
    assert sorted(h.chain for h in served.hypotheses) == [0, 1]
    assert sorted(h.chain for h in pooled.hypotheses) == [0, 1, ONE_SHOT_CHAIN]
    assert [h.chain for h in only.hypotheses] == [ONE_SHOT_CHAIN] and only.step_transformations == []
    assert only.timings_ms["denoise"] < served.timings_ms["denoise"]


def test_nonrigid_switch_skips_the_denoiser():
    rng = np.random.default_rng(0)
    src = rng.uniform(-0.3, 0.3, (3000, 3))
    ref = src + 0.01
    pipe = NonRigidPipeline.load(GOLDEN_NONRIGID, threads=1)
    pipe.one_shot = True
    r = pipe.register(src, ref, match_threshold=0.0)
    assert r.num_steps == 0 and "denoise" not in r.timings_ms and len(r.flow) == len(src)


def test_setting_switches_the_served_pipeline():
    import pytest
    from pydantic import ValidationError

    from service.settings import Settings
    from tests.conftest import make_client
    for value, want in (("none", None), ("escalation", "escalation"), ("pooled", "pooled")):
        clients = make_client(GOLDEN, ort_threads=1, one_shot=value)
        try:
            assert next(clients).app.state.pipeline.one_shot == want
        finally:
            clients.close()
    with pytest.raises(ValidationError):
        Settings(one_shot="only")                      # a bench switch, not a serving mode
    assert Settings().one_shot == "none"


class _FixedStatus:
    """A stand-in calibration whose every answer has the given status (escalation follows it)."""

    def __init__(self, status: str) -> None:
        self.value = status

    def confidence(self, features: dict) -> float:
        return 0.9 if self.value == "ok" else 0.1

    def status(self, confidence: float) -> str:
        return self.value

    def reasons(self, features: dict) -> list:
        return []


def test_escalation_mode_adds_the_one_shot_plan_only_when_escalating():
    case = np.load(GOLDEN / "case_000.npz")
    pipe = RegistrationPipeline.load(GOLDEN, threads=1)
    for mode, status, want in ((None, "failed", [0, 1, 2]), ("escalation", "failed", [0, 1, 2, ONE_SHOT_CHAIN]),
                               ("escalation", "ok", [0, 1])):
        pipe.one_shot, pipe.calibration = mode, _FixedStatus(status)
        r = pipe.register(case["src"], case["ref"], num_hypotheses=2, escalate_to=3)
        assert sorted(h.chain for h in r.hypotheses) == want, (mode, status)


def test_one_shot_switch_refuses_an_unknown_mode():
    import pytest
    pipe = RegistrationPipeline.load(GOLDEN, threads=1)
    pipe.one_shot = "none"
    assert pipe.one_shot is None
    with pytest.raises(ValueError, match="one_shot"):
        pipe.one_shot = "always"


def test_calibration_mismatch_names_the_one_shot_modes(tmp_path, capsys):
    """A calibration collected with one one-shot mode does not describe answers of another; the server warns."""
    import json
    import shutil
    from dataclasses import replace

    from service.pipeline.trust import FEATURES, Calibration
    from tests.conftest import make_client
    pipe = RegistrationPipeline.load(GOLDEN, threads=1)
    n = len(FEATURES)
    cal = Calibration(features=list(FEATURES), mean=[0.0] * n, std=[1.0] * n, weights=[0.1] * n, bias=0.0,
                      thresholds={"failed": 0.2, "ok": 0.8})
    for fit_meta, mode, want in (({}, None, None), ({}, "escalation", "one_shot=none"),
                                 ({"one_shot": "escalation"}, "escalation", None),
                                 ({"one_shot": "escalation"}, None, "one_shot=escalation"),
                                 ({"one_shot": "pooled"}, "escalation", "--one-shot escalation")):
        pipe.calibration, pipe.one_shot = replace(cal, meta=fit_meta), mode
        got = pipe.calibration_mismatch()
        assert (got is None) if want is None else (want in got), (fit_meta, mode, got)
    pipe.calibration = None
    assert pipe.calibration_mismatch() is None                       # no calibration: nothing to mismatch
    model = tmp_path / "model"
    shutil.copytree(GOLDEN, model)
    replace(cal, meta={"one_shot": "none"}).save(model / "calibration.json")
    for mode, warned in (("none", False), ("pooled", True)):
        capsys.readouterr()
        clients = make_client(model, ort_threads=1, one_shot=mode)
        try:
            next(clients)
            lines = [json.loads(x) for x in capsys.readouterr().err.splitlines() if x.startswith("{")]
            got = [x for x in lines if "calibration.json was collected" in x["msg"]]
            assert bool(got) == warned and all(x["level"] == "warning" for x in got), (mode, lines)
        finally:
            clients.close()
