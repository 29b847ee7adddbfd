"""Tier 5, HTTP: load behaviour (queue, 429/503, deadlines -> 504, cancellation), async jobs, /metrics.

A slow stand-in pipeline makes the timings deterministic: it 'works' in 20 ms steps and calls the progress
hook at each, exactly like the real pipeline does at every DDIM step, so we can see where the work stopped.
"""
from __future__ import annotations

import asyncio
import threading
import time
from types import SimpleNamespace

import httpx
import numpy as np
import pytest

from service.execution import Cancelled, CancelToken, DeadlineExceeded, Executor, QueueFull
from service.main import create_app
from service.pipeline import HypothesisOut, RegistrationResult
from service.settings import Settings
from tests.service.test_api import is_problem

PTS = np.random.default_rng(0).uniform(-1, 1, (300, 3)).round(4).tolist()


class SlowPipeline:
    """register() takes ``steps`` x 20 ms and records how far it got."""

    def __init__(self, steps: int = 10) -> None:
        self.steps = steps
        self.manifest = SimpleNamespace(model_name="slow-fake", version="0")
        self.started = 0
        self.finished = 0
        self.stopped_at: list[int] = []
        self.lock = threading.Lock()

    def register(self, src, ref, *, progress, **kw) -> RegistrationResult:
        with self.lock:
            self.started += 1
        for i in range(self.steps):
            try:
                progress("denoise", i, self.steps)
            except Exception:
                with self.lock:
                    self.stopped_at.append(i)
                raise
            time.sleep(0.02)
        with self.lock:
            self.finished += 1
        eye = np.eye(4)
        return RegistrationResult(
            transformation=eye, fitness=1.0, inlier_rmse=0.0, correspondences=np.zeros((0, 3)), inlier_ratio=1.0,
            num_steps=1, seed=0, voxel_size=0.025, voxel_size_source="auto", refined=False, num_superpoints={"source": 300, "target": 300},
            step_transformations=[eye], hypotheses=[HypothesisOut(eye, 1.0, 1.0, 3, 0)], ambiguity=0.0, prior={"dof": 6},
            trust_features={"fitness": 1.0}, confidence=None, status=None, estimated_overlap=1.0,
            timings_ms={"denoise": 20.0 * self.steps, "total": 20.0 * self.steps})

    def info(self) -> dict:
        return {"model_name": "slow-fake"}


def app_with(fake: SlowPipeline, **settings):
    app = create_app(Settings(**settings))
    app.state.pipeline = fake                    # no lifespan: ASGITransport does not run it
    return app


def client(app) -> httpx.AsyncClient:
    return httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test", timeout=30)


def post(c: httpx.AsyncClient, **opts):
    return c.post("/register", json={"source": PTS, "target": PTS, **opts})


def run(coro):
    return asyncio.run(coro)


def test_excess_requests_get_429_with_retry_after_and_admitted_ones_finish():
    fake = SlowPipeline(steps=10)
    app = app_with(fake, max_concurrency=1, max_queue=1)

    async def go():
        async with client(app) as c:
            return await asyncio.gather(*[post(c) for _ in range(6)])
    rs = run(go())
    codes = sorted(r.status_code for r in rs)
    assert codes == [200, 200, 429, 429, 429, 429], codes
    for r in rs:
        if r.status_code == 429:
            assert is_problem(r, 429)["type"].endswith("queue-full") and r.headers["retry-after"] == "1"
    assert fake.finished == 2


def test_queue_timeout_is_503():
    fake = SlowPipeline(steps=25)                 # 0.5 s of work
    app = app_with(fake, max_concurrency=1, max_queue=1, queue_timeout_s=0.1)

    async def go():
        async with client(app) as c:
            return await asyncio.gather(post(c), post(c))
    rs = run(go())
    assert sorted(r.status_code for r in rs) == [200, 503]
    bad = next(r for r in rs if r.status_code == 503)
    assert is_problem(bad, 503)["type"].endswith("overloaded") and bad.headers["retry-after"] == "1"


def test_deadline_is_504_and_the_work_stops():
    fake = SlowPipeline(steps=100)                # 2 s of work
    app = app_with(fake)

    async def go():
        async with client(app) as c:
            t0 = time.perf_counter()
            r = await post(c, timeout_ms=200)
            return r, time.perf_counter() - t0
    r, dt = run(go())
    body = is_problem(r, 504)
    assert "deadline" in body["detail"] and dt < 1.0
    time.sleep(0.1)
    assert fake.stopped_at and fake.stopped_at[0] < 20 and fake.finished == 0   # stopped, not left running


def test_executor_cancels_when_the_client_goes_away():
    ex = Executor(1, 0, 5.0)
    fake = SlowPipeline(steps=100)
    token = CancelToken()
    t_gone = time.monotonic() + 0.15

    async def watch() -> bool:
        return time.monotonic() > t_gone

    async def go():
        ex.admit()
        return await ex.run(lambda: fake.register(None, None, progress=token.check), token, watch=watch)
    with pytest.raises(Cancelled):
        run(go())
    time.sleep(0.1)
    assert fake.stopped_at and fake.stopped_at[0] < 30 and fake.finished == 0
    assert ex.running == 0 and ex.waiting == 0     # the slot came back once the worker had stopped
    ex.shutdown()


def test_executor_admission_counts():
    ex = Executor(1, 2, 1.0)
    ex.admit(), ex.admit(), ex.admit()
    with pytest.raises(QueueFull):
        ex.admit()
    ex.admit(bounded=False)                       # jobs are bounded by the job store instead
    assert ex.waiting == 4
    ex.shutdown()


def test_cancel_token_deadline_and_progress():
    t = CancelToken(deadline=time.monotonic() - 1)
    with pytest.raises(DeadlineExceeded):
        t.check("denoise", 3, 10)
    assert (t.stage, t.done, t.total) == ("denoise", 3, 10) and t.cancelled
    u = CancelToken()
    u.check("pose", 1, 3)
    u.cancel(Cancelled("bye"))
    with pytest.raises(Cancelled):
        u.check()


def wait_job(c: httpx.AsyncClient, jid: str, until: set[str], timeout: float = 10.0):
    async def go():
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            v = (await c.get(f"/jobs/{jid}")).json()
            if v["status"] in until:
                return v
            await asyncio.sleep(0.02)
        raise AssertionError(f"job {jid} still {v['status']}")
    return go()


def test_job_lifecycle_progress_and_result():
    fake = SlowPipeline(steps=15)
    app = app_with(fake)

    async def go():
        async with client(app) as c:
            r = await c.post("/jobs", json={"source": PTS, "target": PTS})
            assert r.status_code == 202, r.text
            jid = r.json()["id"]
            assert r.headers["location"] == f"/jobs/{jid}"
            running = await wait_job(c, jid, {"running"})
            done = await wait_job(c, jid, {"succeeded", "failed"})
            return running, done
    running, done = run(go())
    assert running["progress"]["stage"] in ("queued", "denoise") and running["progress"]["total_steps"] in (0, 15)
    assert done["status"] == "succeeded" and done["result"]["model"]["name"] == "slow-fake"
    assert done["result"]["transformation"] == np.eye(4).tolist()


def test_job_delete_cancels_running_work_and_unknown_is_404():
    fake = SlowPipeline(steps=200)
    app = app_with(fake)

    async def go():
        async with client(app) as c:
            jid = (await c.post("/jobs", json={"source": PTS, "target": PTS})).json()["id"]
            v = await wait_job(c, jid, {"running"})
            while v["progress"]["stage"] != "denoise":
                await asyncio.sleep(0.02)
                v = (await c.get(f"/jobs/{jid}")).json()
            d = await c.delete(f"/jobs/{jid}")
            await asyncio.sleep(0.15)
            gone = await c.get(f"/jobs/{jid}")
            missing = await c.delete("/jobs/nope")
            return d, gone, missing
    d, gone, missing = run(go())
    assert d.status_code == 200 and d.json()["status"] == "cancelled"
    assert fake.stopped_at and fake.finished == 0
    is_problem(gone, 404)
    assert is_problem(missing, 404)["type"].endswith("job-not-found")


def test_finished_jobs_expire_after_ttl_and_store_is_bounded():
    fake = SlowPipeline(steps=1)
    app = app_with(fake, job_ttl_s=0.2, max_jobs=2)

    async def go():
        async with client(app) as c:
            a = (await c.post("/jobs", json={"source": PTS, "target": PTS})).json()["id"]
            b = (await c.post("/jobs", json={"source": PTS, "target": PTS})).json()["id"]
            full = await c.post("/jobs", json={"source": PTS, "target": PTS})
            await wait_job(c, a, {"succeeded"})
            await wait_job(c, b, {"succeeded"})
            await asyncio.sleep(0.3)
            expired = await c.get(f"/jobs/{a}")
            again = await c.post("/jobs", json={"source": PTS, "target": PTS})
            return full, expired, again
    full, expired, again = run(go())
    assert is_problem(full, 429)["type"].endswith("queue-full")
    is_problem(expired, 404)
    assert again.status_code == 202


def test_bad_job_body_is_422_before_a_job_exists():
    app = app_with(SlowPipeline())

    async def go():
        async with client(app) as c:
            r = await c.post("/jobs", json={"source": PTS})
            return r, app.state.jobs.counts()
    r, counts = run(go())
    is_problem(r, 422)
    assert sum(counts.values()) == 0


def test_metrics_expose_requests_stages_errors_and_queue():
    app = app_with(SlowPipeline(steps=2))

    async def go():
        async with client(app) as c:
            await post(c)
            await c.post("/register", json={"source": PTS})
            return await c.get("/metrics")
    r = run(go())
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    text = r.text
    assert 'diffreg_requests_total{route="/register",status="200"} 1.0' in text
    assert 'diffreg_requests_total{route="/register",status="422"} 1.0' in text
    assert 'diffreg_stage_duration_seconds_count{stage="denoise"} 1.0' in text
    assert 'diffreg_errors_total{type="invalid-input"} 1.0' in text
    assert "diffreg_queue_depth 0.0" in text and "diffreg_in_flight 0.0" in text
    assert 'diffreg_request_duration_seconds_bucket{le="0.05",route="/register"}' in text
