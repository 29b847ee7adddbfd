"""The fuzz harness itself, cheaply: the committed corpus replays through every target without a contract
violation, the fallback mutation engine runs, and (where atheris is installed) libFuzzer runs a few thousand
inputs.  The long runs are ``bench/reliability.py --fuzz-seconds N``."""
from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from service.pipeline import parse as parse_mod
from tests.conftest import ROOT
from tests.fuzz import fuzz_parsers, make_corpus
from tests.fuzz.targets import TARGETS, make_target

CORPUS = make_corpus.CORPUS


@pytest.fixture(autouse=True)
def no_safety_net(monkeypatch):
    monkeypatch.setattr(parse_mod, "_SAFETY_NET", False)


def test_corpus_is_small_and_complete():
    files = [p for p in CORPUS.rglob("*") if p.is_file()]
    assert {p.parent.name for p in files} == set(TARGETS)
    assert sum(p.stat().st_size for p in files) < 256 * 1024 and all(p.stat().st_size < 8192 for p in files)
    expected = make_corpus.seeds()
    for target, seeds in expected.items():
        on_disk = {p.name for p in (CORPUS / target).iterdir()}
        assert set(seeds) == on_disk, f"tests/fuzz/corpus/{target} is stale: run python -m tests.fuzz.make_corpus"
        if target not in ("las", "npz"):                      # laspy and zipfile stamp the date
            for name, data in seeds.items():
                assert (CORPUS / target / name).read_bytes() == data, f"{target}/{name} is stale"


@pytest.mark.parametrize("target", TARGETS)
def test_corpus_replays_cleanly(target):
    fn = make_target(target)
    files = sorted((CORPUS / target).iterdir())
    assert files
    for p in files:
        fn(p.read_bytes())                                    # raises on a contract violation


@pytest.mark.parametrize("target", ["ply", "npz", "json"])
def test_mutation_engine_runs(target, tmp_path):
    args = argparse.Namespace(seconds=60, runs=150, seed=1, artifacts=str(tmp_path / "art"), work=None)
    out = fuzz_parsers.run_mutation(target, args)
    assert out["runs"] == 150 and out["coverage_arcs"] > 20 and out["corpus"] >= len(fuzz_parsers.seeds(target))
    assert out["crashes"] == [], out["crashes"]


def test_mutation_engine_reports_a_crash(tmp_path, monkeypatch):
    """The oracle: a planted bug in a parser is found, saved, and the run fails."""
    real = parse_mod._parse_text

    def planted(buf, fmt, ctx):
        if b"9" in bytes(buf):
            raise ZeroDivisionError("planted")
        return real(buf, fmt, ctx)

    monkeypatch.setattr(parse_mod, "_parse_text", planted)
    args = argparse.Namespace(seconds=60, runs=300, seed=0, artifacts=str(tmp_path / "art"), work=None)
    out = fuzz_parsers.run_mutation("text", args)
    assert out["crashes"] and "ZeroDivisionError" in out["crashes"][0]["error"]
    assert (tmp_path / "art" / out["crashes"][0]["input"]).exists()


@pytest.mark.skipif(not fuzz_parsers.have_atheris(), reason="atheris not installed (the mutation engine is used)")
@pytest.mark.parametrize("target", ["ply", "gzip"])
def test_atheris_smoke(target, tmp_path):
    r = subprocess.run([sys.executable, "-m", "tests.fuzz.fuzz_parsers", target, "--runs", "3000",
                        "--work", str(tmp_path / "work"), "--artifacts", str(tmp_path / "art")],
                       cwd=ROOT, capture_output=True, text=True, timeout=300,
                       env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Done 3000 runs" in r.stderr and "stat::number_of_executed_units: 3000" in r.stderr
    assert not list((tmp_path / "art").glob("*")) if (tmp_path / "art").exists() else True
