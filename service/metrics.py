"""Prometheus metrics, one registry per app (tests build several apps in one process)."""
from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

LATENCY_BUCKETS = (0.05, 0.1, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 5.0, 8.0, 13.0, 21.0, 34.0, 60.0, float("inf"))


class Metrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("diffreg_requests_total", "HTTP requests by route and status",
                                ["route", "status"], registry=r)
        self.latency = Histogram("diffreg_request_duration_seconds", "HTTP request latency by route", ["route"],
                                 buckets=LATENCY_BUCKETS, registry=r)
        self.stage = Histogram("diffreg_stage_duration_seconds", "pipeline stage latency", ["stage"],
                               buckets=LATENCY_BUCKETS, registry=r)
        self.errors = Counter("diffreg_errors_total", "error responses by problem type", ["type"], registry=r)
        self.queue_depth = Gauge("diffreg_queue_depth", "registrations admitted and waiting for a slot", registry=r)
        self.in_flight = Gauge("diffreg_in_flight", "registrations running in worker threads", registry=r)
        self.jobs = Gauge("diffreg_jobs", "async jobs held, by status", ["status"], registry=r)
        self.ambiguity = Histogram("diffreg_ambiguity", "ambiguity score of answered registrations",
                                   buckets=(0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0), registry=r)

    def executor_changed(self, waiting: int, running: int) -> None:
        self.queue_depth.set(waiting)
        self.in_flight.set(running)

    def observe_stages(self, timings_ms: dict[str, float]) -> None:
        for stage, ms in timings_ms.items():
            if stage != "total":
                self.stage.labels(stage).observe(ms / 1000.0)

    def render(self) -> bytes:
        return generate_latest(self.registry)
