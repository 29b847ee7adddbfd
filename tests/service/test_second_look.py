"""The rigid pipeline's second look (DIFFREG_SECOND_LOOK=swap, bench/rigid_superpoints_probe.py): when it runs,
which answer it keeps, and that a taken answer reads source -> target like any other."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from service.pipeline import SECOND_LOOK_SUPERPOINTS, Prior, RegistrationPipeline
from service.pipeline.pose import fitness_rmse
from service.pipeline.trust import FEATURES, Calibration
from tests.conftest import GOLDEN, make_client


class _ByDirection:
    """A stand-in calibration: every answer is "failed"; the confidence is `first` for a pass whose source has
    the golden source's number of fine points and `second` for the other direction."""

    def __init__(self, n_src_fine: int, first: float, second: float) -> None:
        self.n, self.first, self.second = n_src_fine, first, second
        self.meta: dict = {}

    def confidence(self, features: dict) -> float:
        return self.first if features["_n"] == self.n else self.second

    def status(self, confidence: float) -> str:
        return "failed"

    def reasons(self, features: dict) -> list:
        return []


@pytest.fixture()
def pipe(monkeypatch):
    import service.pipeline as sp
    real = sp.trust_features

    def tagged(transform, src_f, *a, **k):           # tag each pass's features with its source size
        return {**real(transform, src_f, *a, **k), "_n": len(src_f)}
    monkeypatch.setattr(sp, "trust_features", tagged)
    return RegistrationPipeline.load(GOLDEN, threads=1)


def _case():
    c = np.load(GOLDEN / "case_000.npz")
    return c["src"].astype(np.float64), c["ref"].astype(np.float64)


def _n_fine(pipe, pts):
    return len(pipe._prepare(pts - pts.mean(0), None, "source").points_f)


def test_off_by_default_and_unknown_modes_refused():
    p = RegistrationPipeline.load(GOLDEN, threads=1)
    assert p.second_look is None
    p.second_look = "none"
    assert p.second_look is None
    with pytest.raises(ValueError, match="second_look"):
        p.second_look = "mirror"


def test_taken_answer_is_inverted_and_reads_source_to_target(pipe):
    src, ref = _case()
    pipe.calibration = _ByDirection(_n_fine(pipe, src), first=0.1, second=0.6)
    plain = pipe.register(src, ref, num_hypotheses=1, escalate_to=None)
    assert plain.second_look is None and "second_look" not in plain.timings_ms
    pipe.second_look = "swap"
    stages: list[str] = []
    r = pipe.register(src, ref, num_hypotheses=1, escalate_to=None, progress=lambda s, d, t: stages.append(s))
    assert r.second_look == "taken" and r.confidence == 0.6 and r.status == "failed"
    first_pass = stages[:stages.index("second_look/preprocess")]      # the second pass's stages say so
    assert first_pass[0] == "preprocess" and "preprocess" not in stages[len(first_pass):]
    assert all(s.startswith("second_look/") for s in stages[len(first_pass):])
    assert r.timings_ms["second_look"] > 0 and r.timings_ms["total"] >= r.timings_ms["second_look"]
    again = pipe._register_once(ref, src, max_superpoints=SECOND_LOOK_SUPERPOINTS, num_steps=None, seed=0,
                                voxel_size=None, refine=True, num_hypotheses=1, progress=None, prior=None,
                                escalate_to=None)[0]
    np.testing.assert_allclose(r.transformation @ again.transformation, np.eye(4), atol=1e-9)
    np.testing.assert_array_equal(r.correspondences[:, 0], again.correspondences[:, 1])   # source indices first
    assert r.correspondences[:, 0].max() < len(src) and r.correspondences[:, 1].max() < len(ref)
    assert r.num_superpoints == {"source": again.num_superpoints["target"], "target": again.num_superpoints["source"]}
    # fitness is the share of the source, as for any answer: recomputed on the source, not the second pass's
    f_fine = fitness_rmse(src[::7], cKDTree(ref), r.transformation, 2.0 * r.voxel_size)[0]
    assert abs(r.fitness - f_fine) < 0.1 and r.estimated_overlap == r.fitness
    for h in r.hypotheses:                           # every hypothesis maps source -> target too
        assert np.allclose(h.transformation[3], [0, 0, 0, 1])


def test_kept_when_the_second_look_is_not_more_confident(pipe):
    src, ref = _case()
    pipe.calibration = _ByDirection(_n_fine(pipe, src), first=0.5, second=0.4)
    pipe.second_look = "swap"
    r = pipe.register(src, ref, num_hypotheses=1, escalate_to=None)
    assert r.second_look == "kept" and r.confidence == 0.5 and "second_look" in r.timings_ms


def test_not_run_for_ok_answers_priors_polish_or_when_the_caller_says_no(pipe):
    src, ref = _case()
    n = _n_fine(pipe, src)
    pipe.second_look = "swap"
    pipe.calibration = _ByDirection(n, first=0.1, second=0.9)
    for kw in ({"prior": Prior(dof="3")}, {"prior": Prior(init=np.eye(4))}, {"second_look": False},
               {"polish": lambda t, refine: t}):
        r = pipe.register(src, ref, num_hypotheses=1, escalate_to=None, **kw)
        assert r.second_look is None and "second_look" not in r.timings_ms, kw
    pipe.calibration = _ByDirection(n, first=0.9, second=0.95)
    pipe.calibration.status = lambda confidence: "ok"
    assert pipe.register(src, ref, num_hypotheses=1, escalate_to=None).second_look is None
    pipe.calibration = None                          # no calibration: no status, nothing to compare
    assert pipe.register(src, ref, num_hypotheses=1, escalate_to=None).second_look is None


class _Reports:
    """A stand-in SECOND_LOOK_CALIBRATION: every answer gets this confidence and status."""

    def __init__(self, confidence: float, status: str) -> None:
        self.c, self.s = confidence, status

    def confidence(self, features: dict) -> float:
        return self.c

    def status(self, confidence: float) -> str:
        return self.s

    def reasons(self, features: dict) -> list:
        return [{"feature": "fitness"}]


def test_second_look_calibration_reports_and_calibration_json_decides(pipe):
    """With SECOND_LOOK_CALIBRATION, every answer of a second-look request (first pass ok, kept or taken) reads its
    confidence, status and reasons from it; which pass answers is still decided by calibration.json. Requests the
    second look does not serve (priors, polish, second_look=False) keep calibration.json's."""
    src, ref = _case()
    n = _n_fine(pipe, src)
    pipe.second_look = "swap"
    pipe.second_look_calibration = _Reports(0.77, "uncertain")
    for first, second, want in ((0.1, 0.6, "taken"), (0.5, 0.4, "kept")):
        pipe.calibration = _ByDirection(n, first=first, second=second)
        r = pipe.register(src, ref, num_hypotheses=1, escalate_to=None)
        assert (r.second_look, r.confidence, r.status) == (want, 0.77, "uncertain")
        assert r.trust_reasons == [{"feature": "fitness"}]
    pipe.calibration = _ByDirection(n, first=0.9, second=0.95)
    pipe.calibration.status = lambda confidence: "ok"
    r = pipe.register(src, ref, num_hypotheses=1, escalate_to=None)
    assert (r.second_look, r.confidence, r.status) == (None, 0.77, "uncertain")   # not run, still reported
    pipe.calibration = _ByDirection(n, first=0.1, second=0.9)
    for kw in ({"prior": Prior(dof="3")}, {"second_look": False}, {"polish": lambda t, refine: t}):
        r = pipe.register(src, ref, num_hypotheses=1, escalate_to=None, **kw)
        assert (r.second_look, r.confidence, r.status) == (None, 0.1, "failed"), kw
    pipe.second_look = None                          # off: calibration.json's, the file is not used
    assert pipe.register(src, ref, num_hypotheses=1, escalate_to=None).confidence == 0.1


def test_calibration_mismatch_and_setting(tmp_path):
    import shutil
    pipe = RegistrationPipeline.load(GOLDEN, threads=1)
    n = len(FEATURES)
    cal = Calibration(features=list(FEATURES), mean=[0.0] * n, std=[1.0] * n, weights=[0.1] * n, bias=0.0,
                      thresholds={"failed": 0.2, "ok": 0.8})
    pipe.calibration, pipe.second_look = replace(cal, meta={}), "swap"
    assert pipe.second_look_calibration is None
    assert "without calibration-second-look.json" in pipe.calibration_mismatch()
    assert "--second-look swap --collect-with" in pipe.calibration_mismatch()
    sl = replace(cal, meta={"second_look": "swap", "collected_with": {"thresholds": dict(cal.thresholds)}})
    pipe.second_look_calibration = sl
    assert pipe.calibration_mismatch() is None
    pipe.second_look_calibration = replace(sl, meta={**sl.meta, "collected_with": {"thresholds": {"ok": 0.5}}})
    assert "another calibration.json decided" in pipe.calibration_mismatch()
    pipe.second_look_calibration = replace(sl, meta={})
    assert "collected with second_look=none" in pipe.calibration_mismatch()
    pipe.second_look = None                          # off: the second-look file does not matter
    assert pipe.calibration_mismatch() is None
    pipe.calibration = replace(cal, meta={"second_look": "swap"})   # a calibration.json fit on second looks
    assert "second_look=swap" in pipe.calibration_mismatch()
    # load() reads the file beside calibration.json, and refuses a broken one
    d = tmp_path / "m"
    shutil.copytree(GOLDEN, d)
    cal.save(d / "calibration-second-look.json")
    assert RegistrationPipeline.load(d, threads=1).second_look_calibration is None   # nothing decided: unused
    cal.save(d / "calibration.json")
    assert RegistrationPipeline.load(d, threads=1).second_look_calibration.thresholds == cal.thresholds
    (d / "calibration-second-look.json").write_text("{}")
    from service.errors import ModelContractError
    with pytest.raises(ModelContractError, match="calibration-second-look.json"):
        RegistrationPipeline.load(d, threads=1)
    for value, want in (("none", None), ("swap", "swap")):
        clients = make_client(GOLDEN, ort_threads=1, second_look=value)
        try:
            assert next(clients).app.state.pipeline.second_look == want
        finally:
            clients.close()


def test_http_answer_says_which_look_answered(monkeypatch):
    """With the setting on, a failed first answer gets the second look and the JSON says so; off, no field."""
    import service.pipeline as sp
    from tests.property.formats import ply_bytes
    src, ref = _case()
    for setting, want in (("swap", {"kept", "taken"}), ("none", {None})):
        clients = make_client(GOLDEN, ort_threads=1, second_look=setting)
        try:
            client = next(clients)
            pipe = client.app.state.pipeline
            pipe.calibration = _ByDirection(-1, first=0.1, second=0.2)        # every pass "failed"
            monkeypatch.setattr(sp, "trust_features", lambda *a, **k: {"_n": 0})
            files = {"source": ("s.ply", ply_bytes(src)), "target": ("t.ply", ply_bytes(ref))}
            r = client.post("/register", files=files, data={"num_hypotheses": "1"})
            assert r.status_code == 200, r.text
            assert r.json().get("second_look") in want, (setting, r.json().get("second_look"))
        finally:
            clients.close()
            monkeypatch.undo()


def test_bad_setting_refused_and_a_second_pass_bad_input_keeps_the_first_answer(pipe, monkeypatch):
    from pydantic import ValidationError

    from service.errors import BadInput
    from service.settings import Settings
    with pytest.raises(ValidationError):
        Settings(second_look="always")
    src, ref = _case()
    pipe.calibration = _ByDirection(_n_fine(pipe, src), first=0.1, second=0.9)
    pipe.second_look = "swap"
    once = pipe._register_once

    def refuse_swapped(source, target, **kw):
        if kw.get("max_superpoints"):
            raise BadInput("target: degenerate", field="source")
        return once(source, target, **kw)
    monkeypatch.setattr(pipe, "_register_once", refuse_swapped)
    r = pipe.register(src, ref, num_hypotheses=1, escalate_to=None)
    assert r.second_look == "kept" and r.confidence == 0.1
