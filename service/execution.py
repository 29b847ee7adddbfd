"""Admission and execution of registrations: a bounded queue in front of a fixed pool of worker threads.

    request --admit (429 when queue + running are full)--> wait for a slot (503 after queue_timeout_s)
            --> worker thread runs pipeline.register(progress=token.check ...) --> result
    the token aborts the work at the next DDIM step / RANSAC batch when the deadline passes (504),
    the client disconnects, or a job is deleted; nothing keeps running for a caller who is gone.

Same shape as Triton's dynamic-batcher queue policy (max queue size, queue timeout, reject with an error)
without the batching: one request is one pipeline call.
"""
from __future__ import annotations

import asyncio
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Awaitable, Callable, TypeVar

from service.errors import DiffRegError

T = TypeVar("T")


class QueueFull(DiffRegError):
    status = 429
    type_ = "queue-full"
    title = "Too many requests"


class Busy(DiffRegError):
    status = 503
    type_ = "overloaded"
    title = "Service overloaded"


class DeadlineExceeded(DiffRegError):
    status = 504
    type_ = "deadline-exceeded"
    title = "Deadline exceeded"


class Cancelled(DiffRegError):
    """The caller went away or deleted the job (499 is nginx's 'client closed request')."""

    status = 499
    type_ = "cancelled"
    title = "Cancelled"


class CancelToken:
    """Shared between the event loop and a worker thread; ``check`` raises in the worker once cancelled."""

    def __init__(self, deadline: float | None = None) -> None:
        self.deadline = deadline                 # time.monotonic() value, or None
        self._reason: DiffRegError | None = None
        self.stage, self.done, self.total = "queued", 0, 0

    def cancel(self, reason: DiffRegError) -> None:
        self._reason = self._reason or reason

    @property
    def cancelled(self) -> bool:
        return self._reason is not None

    def check(self, stage: str = "", done: int = 0, total: int = 0) -> None:
        """The pipeline's progress hook: records progress, raises when cancelled or past the deadline."""
        if stage:
            self.stage, self.done, self.total = stage, done, total
        if self._reason is not None:
            raise self._reason
        if self.deadline is not None and time.monotonic() > self.deadline:
            self.cancel(DeadlineExceeded("the request ran past its deadline (timeout_ms) and was stopped"))
            raise self._reason  # type: ignore[misc]


class Executor:
    """``concurrency`` worker threads and at most ``queue`` admitted requests waiting for one."""

    def __init__(self, concurrency: int, queue: int, queue_timeout_s: float,
                 on_change: Callable[[int, int], None] | None = None) -> None:
        self.concurrency, self.queue, self.queue_timeout_s = concurrency, queue, queue_timeout_s
        self._pool = ThreadPoolExecutor(max_workers=concurrency, thread_name_prefix="register")
        self._slots = threading.Semaphore(concurrency)
        self._lock = threading.Lock()
        self.waiting = 0
        self.running = 0
        self._on_change = on_change or (lambda waiting, running: None)

    def _changed(self) -> None:
        self._on_change(self.waiting, self.running)

    def admit(self, bounded: bool = True) -> None:
        """Reserve a queue place or raise QueueFull (429); pair with ``run``. Jobs (bounded=False) are
        bounded by the job store instead."""
        with self._lock:
            if bounded and self.waiting + self.running >= self.concurrency + self.queue:
                raise QueueFull(f"{self.running} registrations running and {self.waiting} queued "
                                f"(limits {self.concurrency} + {self.queue}); retry later")
            self.waiting += 1
        self._changed()

    def withdraw(self) -> None:
        """Give back a place reserved by ``admit`` without running (the request failed before it ran)."""
        with self._lock:
            self.waiting -= 1
        self._changed()

    async def run(self, fn: Callable[[], T], token: CancelToken, watch: Callable[[], Awaitable[bool]] | None = None,
                  wait_forever: bool = False) -> T:
        """After ``admit``: wait for a slot (503 after queue_timeout_s unless wait_forever), run ``fn`` in a
        worker thread, and cancel the token when ``watch()`` turns true (client gone) or the deadline passes."""
        loop = asyncio.get_running_loop()
        try:
            t_end = None if wait_forever else time.monotonic() + self.queue_timeout_s
            while not self._slots.acquire(blocking=False):
                token.check()                                    # deadline / cancel while queued
                if watch is not None and await watch():
                    raise Cancelled("client disconnected while queued")
                if t_end is not None and time.monotonic() > t_end:
                    raise Busy(f"no registration slot became free within {self.queue_timeout_s:.0f} s; retry later")
                await asyncio.sleep(0.02)
        finally:
            with self._lock:
                self.waiting -= 1
        with self._lock:
            self.running += 1
        self._changed()
        fut = loop.run_in_executor(self._pool, fn)
        try:
            while True:
                done, _ = await asyncio.wait({fut}, timeout=0.1)
                if done:
                    return fut.result()
                if watch is not None and not token.cancelled and await watch():
                    token.cancel(Cancelled("client disconnected"))
                if token.deadline is not None and time.monotonic() > token.deadline and not token.cancelled:
                    token.cancel(DeadlineExceeded("the request ran past its deadline (timeout_ms) and was stopped"))
        finally:
            # the worker stops at its next progress check; the slot is freed when it has really stopped
            def release(_: Any) -> None:
                self._slots.release()
                with self._lock:
                    self.running -= 1
                self._changed()
            fut.add_done_callback(release)

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
