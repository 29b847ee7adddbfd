"""Schema-driven fuzzing of the HTTP API with schemathesis (tests/property/api_fuzz.py), bounded for CI:
50 generated cases per operation and mode (DIFFREG_PROPERTY_SCALE multiplies), the coverage phase, and 10
valid registrations.  bench/reliability.py runs the same driver with thousands of cases."""
from __future__ import annotations

import json
import os

import pytest

pytest.importorskip("schemathesis")

from tests.property.api_fuzz import KNOWN_ISSUES, build_app, fuzz_api  # noqa: E402

SCALE = max(1, int(os.environ.get("DIFFREG_PROPERTY_SCALE", "1")))


def _report(stats) -> str:
    s = stats.summary()
    return json.dumps({k: s[k] for k in ("requests", "by_status", "server_errors", "failures", "uncaught")},
                      indent=1)[:8000]


def test_api_fuzz_no_5xx_and_answers_conform_to_the_schema():
    stats = fuzz_api(max_examples=50 * SCALE, valid=10 * SCALE, coverage=True)
    assert stats.requests >= 500, _report(stats)
    assert stats.five_xx == 0 and not stats.server_errors, _report(stats)
    assert not stats.uncaught, _report(stats)
    assert not stats.failures, _report(stats)
    assert stats.by_phase_status.get("valid 200", 0) >= 8, _report(stats)   # the 200 answers were checked too
    assert set(stats.known) <= set(KNOWN_ISSUES)


def test_the_fuzzer_reports_a_500():
    """The oracle works: an operation that crashes is found and reported with a reproducible request."""
    app = build_app()

    @app.get("/boom", responses={200: {"description": "never"}})
    def boom(x: int = 0) -> dict:
        raise RuntimeError("planted bug")

    stats = fuzz_api(max_examples=3, valid=0, coverage=False, app=app)
    assert stats.five_xx > 0
    found = [e for e in stats.server_errors if e["operation"] == "GET /boom"]
    assert found and "/boom" in found[0]["request"] and found[0]["status"] == 500


# ------------------------------------------------------------------------------------------------------------
# regressions of mismatches the fuzzing found (fixed): problem+json documented, Allow on 405
# ------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def spec():
    return build_app().openapi()


def test_error_answers_document_problem_json(spec):
    bad = []
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            for code, resp in op.get("responses", {}).items():
                if code.startswith(("4", "5")) and "content" in resp and "application/problem+json" not in resp["content"]:
                    bad.append(f"{method.upper()} {path} {code}")
    assert not bad, bad


def test_405_carries_an_allow_header(golden_dir):
    from tests.conftest import make_client

    for c in make_client(golden_dir):
        r = c.put("/register")
        assert r.status_code == 405
        assert r.headers.get("allow") == "POST"
