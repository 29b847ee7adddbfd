"""Async jobs for big inputs: POST /jobs -> 202 + id; GET /jobs/{id} (progress, result); DELETE cancels.

Jobs live in process memory (one store per replica; behind a load balancer, route /jobs/{id} to the replica
that answered the POST, e.g. by the ``X-Upstream`` header nginx adds, or run one replica for jobs). Finished
jobs are kept ``ttl_s`` seconds, then dropped; at most ``max_jobs`` are held (429 beyond).
"""
from __future__ import annotations

import asyncio
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

from service.errors import DiffRegError
from service.execution import CancelToken, Cancelled, QueueFull


class JobNotFound(DiffRegError):
    status = 404
    type_ = "job-not-found"
    title = "No such job"


@dataclass
class Job:
    id: str
    token: CancelToken
    created: float = field(default_factory=time.time)
    status: str = "queued"                      # queued | running | succeeded | failed | cancelled
    finished: float | None = None
    result: dict[str, Any] | None = None
    error: dict[str, Any] | None = None         # problem details
    task: "asyncio.Task[None] | None" = None

    def view(self) -> dict[str, Any]:
        t = self.token
        out: dict[str, Any] = {"id": self.id, "status": self.status, "created": round(self.created, 3),
                               "progress": {"stage": t.stage if self.status == "running" else self.status,
                                            "step": t.done, "total_steps": t.total}}
        if self.finished is not None:
            out["finished"] = round(self.finished, 3)
        if self.result is not None:
            out["result"] = self.result
        if self.error is not None:
            out["error"] = self.error
        return out


class JobStore:
    def __init__(self, ttl_s: float, max_jobs: int) -> None:
        self.ttl_s, self.max_jobs = ttl_s, max_jobs
        self._jobs: dict[str, Job] = {}
        self._lock = threading.Lock()

    def _expire(self) -> None:
        now = time.time()
        for jid in [j.id for j in self._jobs.values() if j.finished is not None and now - j.finished > self.ttl_s]:
            del self._jobs[jid]

    def create(self) -> Job:
        with self._lock:
            self._expire()
            if len(self._jobs) >= self.max_jobs:
                raise QueueFull(f"{len(self._jobs)} jobs held (limit {self.max_jobs}); delete finished jobs or retry")
            job = Job(uuid.uuid4().hex, CancelToken())
            self._jobs[job.id] = job
            return job

    def get(self, job_id: str) -> Job:
        with self._lock:
            self._expire()
            job = self._jobs.get(job_id)
        if job is None:
            raise JobNotFound(f"job {job_id!r} does not exist or has expired (results are kept {self.ttl_s:.0f} s)")
        return job

    def delete(self, job_id: str) -> Job:
        job = self.get(job_id)
        if job.finished is None:
            job.token.cancel(Cancelled(f"job {job_id} was deleted"))
        with self._lock:
            self._jobs.pop(job_id, None)
        return job

    def counts(self) -> dict[str, int]:
        with self._lock:
            out = {s: 0 for s in ("queued", "running", "succeeded", "failed", "cancelled")}
            for j in self._jobs.values():
                out[j.status] = out.get(j.status, 0) + 1
            return out

    def cancel_all(self) -> None:
        with self._lock:
            for j in self._jobs.values():
                if j.finished is None:
                    j.token.cancel(Cancelled("the server is shutting down"))
