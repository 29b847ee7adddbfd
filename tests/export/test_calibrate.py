"""export/calibrate.py: which pipeline collects the answers (--collect-with) and what the fit records.

The pipeline is replaced by a stand-in that returns fixed trust features, so this checks the script's plumbing
in a second; the trust model itself is tested in tests/service/test_trust.py and measured by bench/trust.py."""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import export.calibrate as calibrate  # noqa: E402
from service.pipeline import RegistrationPipeline  # noqa: E402
from service.pipeline.trust import FEATURES, Calibration  # noqa: E402


class _Result:
    def __init__(self, features: dict[str, float]) -> None:
        self.trust_features = features
        self.transformation = np.eye(4)
        self.confidence, self.status = 0.5, "uncertain"


def _pairs(n: int, first: int = 50_000) -> list[dict[str, Any]]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        overlapping = i % 5 != 0
        out.append({"name": f"scene{first + i // 2}" + ("" if overlapping else f"-vs-scene{first + 1 + i // 2}"),
                    "src": rng.normal(size=(10, 3)), "ref": rng.normal(size=(10, 3)),
                    # half of the overlapping pairs have the identity (the stand-in's answer) as ground truth
                    "gt": (np.eye(4) if i % 2 else np.diag([1.0, -1.0, -1.0, 1.0])) if overlapping else None,
                    "overlap": 0.5 if overlapping else 0.0, "overlapping": overlapping})
    return out


@pytest.fixture
def stand_in(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> dict[str, Any]:
    seen: dict[str, Any] = {}

    class Pipeline:
        one_shot = RegistrationPipeline.one_shot          # the real switches ("none" -> None)
        second_look = RegistrationPipeline.second_look

        def __init__(self, manifest: Any, threads: int, calibration: Calibration | None) -> None:
            seen["calibration"] = calibration
            self.manifest = manifest
            self.config = {"pose": {}}
            self.one_shot = None
            self.second_look = None

        def register(self, src: np.ndarray, ref: np.ndarray, seed: int = 0) -> _Result:
            seen["one_shot"] = getattr(self, "one_shot", "unset")
            seen["second_look"] = getattr(self, "second_look", "unset")
            first = self._register_once(src, ref)[0]         # as the real one: one pass, a second with the look
            return self._register_once(ref, src)[0] if self.second_look else first

        def _register_once(self, src: np.ndarray, ref: np.ndarray) -> tuple[_Result, None]:
            rng = np.random.default_rng(len(seen.setdefault("calls", [])))
            seen["calls"].append(1)
            return _Result({k: float(rng.normal()) for k in FEATURES}), None

    class Manifest:
        version = "0.0.0"

        @staticmethod
        def load(path: Path) -> "Manifest":
            return Manifest()

    monkeypatch.setattr(calibrate, "RegistrationPipeline", Pipeline)
    monkeypatch.setattr(calibrate, "ModelManifest", Manifest)
    monkeypatch.setattr(calibrate, "trust_pairs", lambda seeds, n, frac, rng: _pairs(n, seeds.start))
    seen["dir"] = tmp_path
    return seen


def _run(monkeypatch: pytest.MonkeyPatch, *args: str) -> None:
    monkeypatch.setattr(sys, "argv", ["calibrate.py", *args])
    calibrate.main()


def test_without_collect_with_the_answers_come_from_an_uncalibrated_pipeline(
        stand_in: dict[str, Any], monkeypatch: pytest.MonkeyPatch) -> None:
    d = stand_in["dir"]
    _run(monkeypatch, "--model-dir", str(d), "--pairs", "40", "--folds", "2", "--threads", "1")
    assert stand_in["calibration"] is None and len(stand_in["calls"]) == 40
    cal = json.loads((d / "calibration.json").read_text())
    assert cal["meta"]["collected_with"] is None and cal["meta"]["pairs"] == 40


def test_collect_with_loads_that_calibration_into_the_pipeline_and_records_it(
        stand_in: dict[str, Any], monkeypatch: pytest.MonkeyPatch) -> None:
    d = stand_in["dir"]
    _run(monkeypatch, "--model-dir", str(d), "--pairs", "40", "--folds", "2", "--threads", "1")
    first = Calibration.load(d / "calibration.json")
    prev = d / "previous.json"
    (d / "calibration.json").rename(prev)
    _run(monkeypatch, "--model-dir", str(d), "--pairs", "40", "--folds", "2", "--threads", "1", "--collect-with", str(prev))
    loaded = stand_in["calibration"]
    assert isinstance(loaded, Calibration) and loaded.thresholds == first.thresholds
    meta = json.loads((d / "calibration.json").read_text())["meta"]
    assert meta["collected_with"]["thresholds"] == first.thresholds
    assert "--collect-with" in meta["command"]


def test_from_rows_refits_without_the_pipeline_and_the_budget_moves_the_failed_threshold(
        stand_in: dict[str, Any], monkeypatch: pytest.MonkeyPatch) -> None:
    d = stand_in["dir"]
    rows = d / "rows.json"
    _run(monkeypatch, "--model-dir", str(d), "--pairs", "60", "--folds", "2", "--threads", "1",
         "--max-failed-correct", "0.0", "--rows-out", str(rows))
    strict = Calibration.load(d / "calibration.json")
    calls = len(stand_in["calls"])
    _run(monkeypatch, "--model-dir", str(d), "--folds", "2", "--from-rows", str(rows), "--max-failed-correct", "0.5")
    assert len(stand_in["calls"]) == calls                                 # no pipeline run
    loose = Calibration.load(d / "calibration.json")
    assert loose.weights == strict.weights                                 # same answers, same fit
    assert loose.thresholds["failed"] > strict.thresholds["failed"]
    assert loose.meta["max_failed_correct"] == 0.5 and "--from-rows" in loose.meta["refit_from_rows"]
    trade = loose.meta["failed_threshold_tradeoff_out_of_fold"]
    assert trade["0.5"]["correct_failed"] >= trade["0.02"]["correct_failed"]


def test_from_rows_takes_several_collections_and_refuses_a_scene_in_two(
        stand_in: dict[str, Any], monkeypatch: pytest.MonkeyPatch) -> None:
    d = stand_in["dir"]
    a, b = d / "a.json", d / "b.json"
    _run(monkeypatch, "--model-dir", str(d), "--pairs", "60", "--folds", "2", "--threads", "1", "--rows-out", str(a))
    _run(monkeypatch, "--model-dir", str(d), "--pairs", "60", "--folds", "2", "--threads", "1",
         "--first-seed", "51000", "--rows-out", str(b))
    _run(monkeypatch, "--model-dir", str(d), "--folds", "2", "--from-rows", str(a), str(b))
    merged = Calibration.load(d / "calibration.json")
    n_a, n_b = (len(json.loads(p.read_text())["rows"]) for p in (a, b))
    assert merged.meta["pairs"] == n_a + n_b and len(merged.meta["collections"]) == 2
    with pytest.raises(SystemExit, match="scenes also in an earlier"):
        _run(monkeypatch, "--model-dir", str(d), "--folds", "2", "--from-rows", str(a), str(a))
    # the files must describe one pipeline; second-look answers refit into their own file
    marked = {}
    for p, look in ((a, "swap"), (b, "swap")):
        saved = json.loads(p.read_text())
        saved["meta"]["second_look"] = look
        marked[p] = d / f"sl-{p.name}"
        marked[p].write_text(json.dumps(saved))
    with pytest.raises(SystemExit, match="different second_look"):
        _run(monkeypatch, "--model-dir", str(d), "--folds", "2", "--from-rows", str(a), str(marked[b]))
    before = (d / "calibration.json").read_text()
    _run(monkeypatch, "--model-dir", str(d), "--folds", "2", "--from-rows", str(marked[a]), str(marked[b]))
    assert (d / "calibration.json").read_text() == before
    assert Calibration.load(d / "calibration-second-look.json").meta["second_look"] == "swap"


def test_one_shot_collects_with_that_pipeline_and_records_it(
        stand_in: dict[str, Any], monkeypatch: pytest.MonkeyPatch) -> None:
    d = stand_in["dir"]
    _run(monkeypatch, "--model-dir", str(d), "--pairs", "40", "--folds", "2", "--threads", "1")
    assert stand_in["one_shot"] is None
    assert json.loads((d / "calibration.json").read_text())["meta"]["one_shot"] == "none"
    _run(monkeypatch, "--model-dir", str(d), "--pairs", "40", "--folds", "2", "--threads", "1", "--one-shot", "escalation")
    assert stand_in["one_shot"] == "escalation"
    assert json.loads((d / "calibration.json").read_text())["meta"]["one_shot"] == "escalation"


def test_second_look_needs_a_calibration_to_collect_with_and_is_recorded(
        stand_in: dict[str, Any], monkeypatch: pytest.MonkeyPatch) -> None:
    d = stand_in["dir"]
    base = ["--model-dir", str(d), "--pairs", "40", "--folds", "2", "--threads", "1"]
    _run(monkeypatch, *base)
    assert stand_in["second_look"] is None
    assert json.loads((d / "calibration.json").read_text())["meta"]["second_look"] == "none"
    with pytest.raises(SystemExit, match="--collect-with"):      # it decides by confidence: none without one
        _run(monkeypatch, *base, "--second-look", "swap")
    single = (d / "calibration.json").read_text()
    _run(monkeypatch, *base, "--second-look", "swap", "--collect-with", str(d / "calibration.json"))
    assert stand_in["second_look"] == "swap"
    # its own file, beside the calibration that decided (left as it was), and tied to it
    assert (d / "calibration.json").read_text() == single
    sl = json.loads((d / "calibration-second-look.json").read_text())
    assert sl["meta"]["second_look"] == "swap"
    assert sl["meta"]["collected_with"]["thresholds"] == json.loads(single)["thresholds"]
    # --rows-out keeps each pass of a second-look request, for studies of its decision
    rows = d / "rows.json"
    _run(monkeypatch, *base, "--second-look", "swap", "--collect-with", str(d / "calibration.json"),
         "--rows-out", str(rows))
    looks = [it["looks"] for it in json.loads(rows.read_text())["rows"]]
    assert len(looks) == 40 and all(len(lk) == 2 for lk in looks)
    assert {"features", "confidence", "status", "correct", "rot_to_first_deg", "move_to_first_m"} <= set(looks[0][1])
    assert looks[0][0]["rot_to_first_deg"] == 0.0
