"""Schema-driven API fuzzing (schemathesis) of the app on the golden tiny model, in process over ASGI.

One driver for the CI test (tests/property/test_api_schema.py, ~50 examples per operation) and the long run
(bench/reliability.py, thousands).  Per operation of ``/openapi.json`` it sends
  * schemathesis' coverage-phase cases (boundary values, missing / wrong-typed fields, undeclared methods),
  * ``max_examples`` generated cases in positive and in negative mode (hypothesis, phase ``generate``),
  * ``valid`` registrations built from the golden clouds (random subsets, formats, gzip, options), because
    generated bodies never hold a parsable cloud; these exercise the 200 answers and their schema,
  * a job round trip (POST /jobs -> poll GET -> DELETE -> GET is 404),
and validates every response with schemathesis' checks (status code, content type, headers and body schema
conformance, no 5xx, negative data rejected).  ``positive_data_acceptance`` is off: the schema cannot say
that a binary field must hold a point cloud.  Failures are collected, not raised, with a curl command each.

Known mismatches (``KNOWN_ISSUES``) are counted apart and do not fail the run; each has a strict-xfail test in
test_api_schema.py that turns red once it is fixed, so the entry can be removed.  For problem+json answers
the body is still validated against the documented schema (the response is re-labelled application/json).
"""
from __future__ import annotations

import collections
import gzip
import io
import json
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

KNOWN_ISSUES: dict[str, str] = {}   # none open; fixed so far: problem+json undocumented, 405 without Allow


@dataclass
class FuzzStats:
    requests: int = 0
    elapsed_s: float = 0.0
    by_status: collections.Counter = field(default_factory=collections.Counter)
    by_operation: collections.Counter = field(default_factory=collections.Counter)
    by_phase: collections.Counter = field(default_factory=collections.Counter)
    by_phase_status: collections.Counter = field(default_factory=collections.Counter)
    server_errors: list[dict[str, Any]] = field(default_factory=list)
    failures: list[dict[str, Any]] = field(default_factory=list)
    uncaught: list[dict[str, Any]] = field(default_factory=list)
    known: collections.Counter = field(default_factory=collections.Counter)
    skipped: list[str] = field(default_factory=list)
    _seen: set = field(default_factory=set, repr=False)
    max_kept: int = 20

    @property
    def five_xx(self) -> int:
        return sum(n for s, n in self.by_status.items() if s >= 500)

    def keep(self, bucket: list, key: Any, item: dict[str, Any]) -> None:
        """Keep the first ``max_kept`` distinct findings (distinct by key), count all of them."""
        if key in self._seen:
            for it in bucket:
                if it.get("key") == str(key):
                    it["count"] = it.get("count", 1) + 1
            return
        self._seen.add(key)
        if len(bucket) < self.max_kept:
            bucket.append({"key": str(key), "count": 1, **item})

    def summary(self) -> dict[str, Any]:
        return {"requests": self.requests, "elapsed_s": round(self.elapsed_s, 1), "five_xx": self.five_xx,
                "uncaught_exceptions": sum(u.get("count", 1) for u in self.uncaught),
                "unknown_failures": sum(f.get("count", 1) for f in self.failures),
                "by_status": {str(k): v for k, v in sorted(self.by_status.items())},
                "by_operation": dict(sorted(self.by_operation.items())),
                "by_phase": dict(sorted(self.by_phase.items())),
                "by_phase_status": dict(sorted(self.by_phase_status.items())),
                "known_issues": {k: {"count": v, "what": KNOWN_ISSUES[k]} for k, v in self.known.items()},
                "server_errors": self.server_errors, "failures": self.failures, "uncaught": self.uncaught,
                "skipped": self.skipped}


# ------------------------------------------------------------------------------------------------------------
# app and schema
# ------------------------------------------------------------------------------------------------------------


def build_app(model_dir: Path | None = None, **overrides: Any) -> Any:
    from service.main import create_app
    from service.settings import Settings
    from tests.conftest import GOLDEN

    kw: dict[str, Any] = {"min_points": 10, "ort_threads": 1, "log_level": "critical", "max_queue": 64,
                          "max_jobs": 256, **overrides}
    return create_app(Settings(model_dir=model_dir or GOLDEN, **kw))


def load_schema(app: Any) -> Any:
    import schemathesis

    return schemathesis.openapi.from_asgi("/openapi.json", app)


def _excluded_checks() -> list[Any]:
    from schemathesis import checks as sc
    from schemathesis.specs.openapi import checks as oc

    return [oc.positive_data_acceptance, sc.max_response_time]


def _known_issue(failure: Any) -> str | None:
    """Map a failure to a KNOWN_ISSUES key (none are open)."""
    return None


def _curl(case: Any) -> str:
    try:
        c = case.as_curl_command()
    except Exception:  # noqa: BLE001 - reporting only
        return f"{case.method} {case.formatted_path}"
    return c if len(c) <= 1500 else c[:1500] + f"... ({len(c)} chars)"


def send_and_check(case: Any, stats: FuzzStats, phase: str) -> Any:
    """Send ``case`` over ASGI, validate the answer, record everything; -> the response (None if it raised)."""
    label = case.operation.label
    stats.requests += 1
    stats.by_operation[label] += 1
    stats.by_phase[phase] += 1
    try:
        response = case.call()
    except Exception as exc:  # noqa: BLE001 - the app raised through its middleware: a 500 behind uvicorn
        stats.by_status[500] += 1
        stats.by_phase_status[f"{phase} 500"] += 1
        item = {"operation": label, "phase": phase, "status": 500,
                "exception": f"{type(exc).__name__}: {str(exc)[:300]}", "request": _curl(case)}
        stats.keep(stats.uncaught, (label, type(exc).__name__), item)
        stats.keep(stats.server_errors, (label, 500, type(exc).__name__), dict(item))
        return None
    status = response.status_code
    stats.by_status[status] += 1
    stats.by_phase_status[f"{phase} {status}"] += 1
    if status >= 500:
        stats.keep(stats.server_errors, (label, status, response.content[:80]), {
            "operation": label, "phase": phase, "status": status,
            "body": response.content[:500].decode("utf-8", "replace"), "request": _curl(case)})
    checked = response
    try:
        case.validate_response(checked, excluded_checks=_excluded_checks())
    except BaseException as group:  # schemathesis' FailureGroup is a BaseExceptionGroup
        if isinstance(group, (KeyboardInterrupt, SystemExit)):
            raise
        for failure in getattr(group, "exceptions", [group]):
            known = _known_issue(failure)
            if known:
                stats.known[known] += 1
                continue
            title = getattr(failure, "title", type(failure).__name__)
            stats.keep(stats.failures, (label, type(failure).__name__, title, status), {
                "operation": label, "phase": phase, "status": status, "check": type(failure).__name__,
                "title": title, "message": str(failure)[:600],
                "body": response.content[:300].decode("utf-8", "replace"), "request": _curl(case)})
    return response


# ------------------------------------------------------------------------------------------------------------
# phases
# ------------------------------------------------------------------------------------------------------------


def run_coverage(schema: Any, stats: FuzzStats) -> None:
    """schemathesis' coverage phase (internal API: skipped with a note if this version lacks it)."""
    try:
        from schemathesis.generation import GenerationMode
        from schemathesis.generation.drivers import CoverageGenerator
        from schemathesis.generation.feedback import FeedbackSources
        from schemathesis.generation.overrides import Override
    except ImportError as e:
        stats.skipped.append(f"coverage phase: {e}")
        return
    for op in operations(schema):
        gen = CoverageGenerator(operation=op, generation_modes=list(GenerationMode),
                                generation_config=schema.config.generation_for(operation=op, phase="coverage"),
                                auth_storage=None, override=Override(), feedback=FeedbackSources())
        for case in gen:
            send_and_check(case, stats, "coverage")


def operations(schema: Any) -> list[Any]:
    return [r.ok() for r in schema.get_all_operations()]


def run_generated(schema: Any, stats: FuzzStats, max_examples: int, seed: int | None = None,
                  modes: Iterable[str] = ("positive", "negative"), time_budget_s: float | None = None) -> None:
    """``max_examples`` hypothesis-generated cases per operation and mode."""
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as hseed
    from hypothesis.errors import Unsatisfiable
    from schemathesis.generation import GenerationMode

    t_end = None if time_budget_s is None else time.monotonic() + time_budget_s
    for op in operations(schema):
        for mode in modes:
            if t_end is not None and time.monotonic() > t_end:
                stats.skipped.append(f"generated {op.label} {mode}: time budget spent")
                continue

            @settings(max_examples=max_examples, deadline=None, database=None, phases=[Phase.generate],
                      suppress_health_check=list(HealthCheck), derandomize=seed is None)
            def test(case: Any) -> None:
                send_and_check(case, stats, f"generated-{mode}")

            test = given(case=op.as_strategy(generation_mode=GenerationMode(mode)))(test)
            if seed is not None:
                test = hseed(seed)(test)
            try:
                test()
            except Unsatisfiable:                  # no parameters to negate (GET /healthz ...)
                pass


def _cloud_file(points: np.ndarray, fmt: str) -> tuple[str, bytes]:
    from tests.property import formats as F

    if fmt == "ply":
        return "c.ply", F.ply_bytes(points)
    if fmt == "ply-ascii":
        return "c.ply", F.ply_bytes(points, "ascii", "f8")
    if fmt == "pcd":
        return "c.pcd", F.pcd_bytes(points, "binary_compressed")
    if fmt == "xyz":
        return "c.xyz", F.text_bytes(points)
    if fmt == "csv":
        return "c.csv", F.text_bytes(points, ",", "x,y,z")
    if fmt == "npy":
        return "c.npy", F.npy_bytes(points)
    if fmt == "npz":
        return "c.npz", F.npz_bytes({"points": points})
    return "c.ply.gz", gzip.compress(F.ply_bytes(points), 1)


def valid_requests(n: int, seed: int = 0) -> Iterable[tuple[str, Any, dict[str, Any]]]:
    """(media type, body, options) for registrations that should succeed (200) or be refused politely (422)."""
    from tests.conftest import GOLDEN, random_rigid

    rng = np.random.default_rng(seed)
    case = np.load(GOLDEN / "case_000.npz")
    src0, ref0 = case["src"], case["ref"]
    fmts = ["ply", "ply-ascii", "pcd", "xyz", "csv", "npy", "npz", "gz"]
    for k in range(n):
        keep_s = rng.random(len(src0)) < rng.uniform(0.3, 1.0)
        keep_r = rng.random(len(ref0)) < rng.uniform(0.3, 1.0)
        src = src0[keep_s] + rng.normal(0, rng.choice([0.0, 0.002]), (int(keep_s.sum()), 3))
        t = random_rigid(rng)
        ref = ref0[keep_r] @ t[:3, :3].T + t[:3, 3]
        opts: dict[str, Any] = {"num_steps": int(rng.integers(1, 5)), "num_hypotheses": int(rng.integers(1, 3)),
                                "seed": int(rng.integers(0, 2**32)), "refine": bool(rng.random() < 0.5),
                                "return_steps": bool(rng.random() < 0.3)}
        if rng.random() < 0.2:
            opts["voxel_size"] = float(rng.choice([0.01, 0.05, 0.2]))
        if k % 2 == 0:
            yield "application/json", {"source": src.tolist(), "target": ref.tolist(), **opts}, opts
        else:
            fs, fr = rng.choice(fmts), rng.choice(fmts)
            yield "multipart/form-data", {"source": _cloud_file(src, fs), "target": _cloud_file(ref, fr),
                                          **{k2: str(v).lower() if isinstance(v, bool) else str(v)
                                             for k2, v in opts.items()}}, opts


def _multipart_case(op: Any, body: dict[str, Any]) -> Any:
    """A Case whose multipart body keeps our filenames (schemathesis would name the files itself)."""
    boundary = "diffregfuzz" + "0" * 8
    out = io.BytesIO()
    for name, value in body.items():
        out.write(f"--{boundary}\r\n".encode())
        if isinstance(value, tuple):
            out.write(f'Content-Disposition: form-data; name="{name}"; filename="{value[0]}"\r\n'
                      "Content-Type: application/octet-stream\r\n\r\n".encode())
            out.write(value[1])
        else:
            out.write(f'Content-Disposition: form-data; name="{name}"\r\n\r\n{value}'.encode())
        out.write(b"\r\n")
    out.write(f"--{boundary}--\r\n".encode())
    return op.Case(body=out.getvalue(), media_type="application/octet-stream",
                   headers={"Content-Type": f"multipart/form-data; boundary={boundary}"})


def run_valid(schema: Any, stats: FuzzStats, n: int, seed: int = 0) -> None:
    """``n`` registrations from the golden clouds to /register, a share of them to /register.png and /jobs."""
    ops = {f"{o.method.upper()} {o.path}": o for o in operations(schema)}
    reg = ops["POST /register"]
    for k, (media, body, _) in enumerate(valid_requests(n, seed)):
        op = reg
        if k % 10 == 9 and "POST /register.png" in ops:
            op = ops["POST /register.png"]
        case = op.Case(body=body, media_type=media) if media == "application/json" else _multipart_case(op, body)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            send_and_check(case, stats, "valid")
        if k % 10 == 4 and "POST /jobs" in ops:
            job_roundtrip(ops, stats, media, body)


def job_roundtrip(ops: dict[str, Any], stats: FuzzStats, media: str, body: Any) -> None:
    create = ops["POST /jobs"]
    case = create.Case(body=body, media_type=media) if media == "application/json" else _multipart_case(create, body)
    r = send_and_check(case, stats, "jobs")
    if r is None or r.status_code != 202:
        return
    job_id = json.loads(r.content)["id"]
    get, delete = ops["GET /jobs/{job_id}"], ops["DELETE /jobs/{job_id}"]
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end:
        g = send_and_check(get.Case(path_parameters={"job_id": job_id}), stats, "jobs")
        if g is None or g.status_code != 200 or json.loads(g.content)["status"] in ("succeeded", "failed", "cancelled"):
            if g is not None and g.status_code == 200 and json.loads(g.content)["status"] != "succeeded":
                stats.keep(stats.failures, ("job", json.loads(g.content)["status"]), {
                    "operation": "GET /jobs/{job_id}", "phase": "jobs", "status": 200, "check": "job-state",
                    "title": "a valid job did not succeed", "message": g.content[:600].decode("utf-8", "replace"),
                    "request": "POST /jobs (valid golden clouds)"})
            break
        time.sleep(0.05)
    send_and_check(delete.Case(path_parameters={"job_id": job_id}), stats, "jobs")
    gone = send_and_check(get.Case(path_parameters={"job_id": job_id}), stats, "jobs")
    if gone is not None and gone.status_code != 404:
        stats.keep(stats.failures, ("job-after-delete", gone.status_code), {
            "operation": "GET /jobs/{job_id}", "phase": "jobs", "status": gone.status_code, "check": "use-after-free",
            "title": "a deleted job is still served", "message": "", "request": f"GET /jobs/{job_id}"})


def fuzz_api(max_examples: int = 50, valid: int = 10, coverage: bool = True, seed: int | None = None,
             app: Any = None, time_budget_s: float | None = None) -> FuzzStats:
    """The whole pass on a fresh app (its lifespan runs once, in schemathesis' ASGI transport)."""
    import logging

    logging.getLogger("python_multipart").setLevel(logging.ERROR)   # it warns on every malformed part header
    logging.getLogger("multipart").setLevel(logging.ERROR)
    stats = FuzzStats()
    t0 = time.monotonic()
    app = app or build_app()
    schema = load_schema(app)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if coverage:
                run_coverage(schema, stats)
            run_valid(schema, stats, valid, seed or 0)
            run_generated(schema, stats, max_examples, seed, time_budget_s=time_budget_s)
    finally:
        _shutdown_lifespans(stats)
    stats.elapsed_s = time.monotonic() - t0
    return stats


def _shutdown_lifespans(stats: FuzzStats) -> None:
    """End the app's lifespan (schemathesis keeps it running for the process otherwise); a failing shutdown
    (the lifespan's cleanup raising) is a finding too."""
    try:
        from schemathesis.python import asgi
    except ImportError:
        return
    try:
        asgi.shutdown_lifespans()
    except BaseException as exc:  # noqa: BLE001 - reported
        if isinstance(exc, (KeyboardInterrupt, SystemExit)):
            raise
        stats.keep(stats.uncaught, ("lifespan-shutdown", type(exc).__name__), {
            "operation": "lifespan shutdown", "phase": "shutdown", "exception": f"{type(exc).__name__}: {exc}"[:300],
            "request": "(none)"})
