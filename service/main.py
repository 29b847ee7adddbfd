"""App factory and lifespan: wiring only. ``create_app(settings)`` so tests can swap settings."""
from __future__ import annotations

from pathlib import Path

import json
import logging
import re
import time
import uuid
from contextlib import asynccontextmanager
from typing import Any, AsyncIterator

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from service import __version__
from service.errors import DiffRegError
from service.schemas import Problem
from service.execution import Executor
from service.jobs import JobStore
from service.metrics import Metrics
from service.pipeline import RegistrationPipeline
from service.pipeline.image_to_cloud import ImageToCloudPipeline
from service.pipeline.nonrigid import NonRigidPipeline
from service.routes import router
from service.security import install_security
from service.settings import Settings, get_settings
from service.viewer import router as viewer_router, static as viewer_static

log = logging.getLogger("diffreg")
_RID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")
PROBLEM = "application/problem+json"


class JsonFormatter(logging.Formatter):
    """One JSON object per line, with the request id when there is one."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {"ts": round(record.created, 3), "level": record.levelname.lower(),
                               "logger": record.name, "msg": record.getMessage()}
        for key in ("request_id", "status", "path", "method", "duration_ms", "timings_ms", "num_superpoints"):
            if hasattr(record, key):
                out[key] = getattr(record, key)
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out)


def configure_logging(level: str) -> None:
    h = logging.StreamHandler()
    h.setFormatter(JsonFormatter())
    log.handlers[:] = [h]
    log.setLevel(level.upper())
    log.propagate = False


def problem(request: Request, status: int, type_: str, title: str, detail: str,
            headers: dict[str, str] | None = None) -> JSONResponse:
    rid = getattr(request.state, "request_id", "") or uuid.uuid4().hex
    body = {"type": f"https://diffreg.dev/problems/{type_}", "title": title, "status": status, "detail": detail,
            "request_id": rid, "instance": str(request.url.path)}
    return JSONResponse(body, status_code=status, media_type=PROBLEM, headers={"X-Request-ID": rid, **(headers or {})})


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    configure_logging(settings.log_level)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.pipeline = RegistrationPipeline.load(settings.model_dir, settings.ort_threads)  # raises on mismatch
        app.state.pipeline.one_shot = settings.one_shot
        app.state.pipeline.second_look = settings.second_look
        mismatch = app.state.pipeline.calibration_mismatch()
        if mismatch:
            log.warning(f"DIFFREG_ONE_SHOT={settings.one_shot}, DIFFREG_SECOND_LOOK={settings.second_look}: {mismatch}")
        log.info(f"model {app.state.pipeline.manifest.model_name} {app.state.pipeline.manifest.version} "
                 f"loaded from {settings.model_dir}")
        nr_dir = settings.nonrigid_model_dir
        if nr_dir is not None and (Path(nr_dir) / "manifest.json").is_file():
            app.state.nonrigid = NonRigidPipeline.load(nr_dir, settings.ort_threads)   # raises on mismatch
            log.info(f"mode nonrigid: model {app.state.nonrigid.manifest.model_name} "
                     f"{app.state.nonrigid.manifest.version} loaded from {nr_dir}")
        else:
            log.info(f"mode nonrigid disabled: no manifest.json in {nr_dir}")
        # RGB-D requests reuse the rigid pipeline; RGB-only ones need the i2c model (raises on mismatch)
        i2c = app.state.image_to_cloud = ImageToCloudPipeline.load(app.state.pipeline, settings.i2c_model_dir,
                                                                   settings.ort_threads, settings.depth_model_dir)
        if i2c.rgb_available:
            rgb = i2c.info()["rgb"]["route_models"]
            log.info("mode image_to_cloud: RGB-D and RGB only, routes " + ", ".join(
                f"{r} ({m['name']} {m['version']})" for r, m in rgb.items()))
        else:
            log.info(f"mode image_to_cloud: RGB-D only (no manifest.json in {settings.depth_model_dir} or "
                     f"{settings.i2c_model_dir})")
        yield
        # uvicorn has stopped accepting and drained in-flight requests (timeout_graceful_shutdown); async jobs
        # that are still queued or running are cancelled at their next step, then the workers are joined
        app.state.jobs.cancel_all()
        app.state.executor.shutdown()
        app.state.pipeline = app.state.nonrigid = app.state.image_to_cloud = None

    app = FastAPI(title="diffreg", version=__version__, lifespan=lifespan,
                  description="Point cloud registration by diffusion in doubly stochastic matrix space (Diff-Reg), "
                              "served with onnxruntime on CPU.")
    app.state.settings = settings
    app.state.pipeline = None
    app.state.nonrigid = None
    app.state.image_to_cloud = None
    app.state.metrics = metrics = Metrics()
    app.state.executor = Executor(settings.max_concurrency, settings.max_queue, settings.queue_timeout_s,
                                  on_change=metrics.executor_changed)
    app.state.jobs = JobStore(settings.job_ttl_s, settings.max_jobs)
    app.include_router(router)
    app.include_router(viewer_router)
    app.mount("/static", viewer_static, name="static")

    install_security(app, settings)   # API key / CORS: off unless DIFFREG_API_KEY / DIFFREG_CORS_ORIGINS

    @app.middleware("http")
    async def request_id(request: Request, call_next: Any) -> Any:
        given = request.headers.get("x-request-id", "")
        request.state.request_id = given if _RID.match(given) else uuid.uuid4().hex
        t0 = time.perf_counter()
        response = await call_next(request)
        response.headers["X-Request-ID"] = request.state.request_id
        route = request.scope.get("route")
        name = getattr(route, "path", "unmatched")
        metrics.requests.labels(name, str(response.status_code)).inc()
        metrics.latency.labels(name).observe(time.perf_counter() - t0)
        log.info("request", extra={"request_id": request.state.request_id, "method": request.method,
                                   "path": request.url.path, "status": response.status_code,
                                   "duration_ms": round((time.perf_counter() - t0) * 1000, 2)})
        return response

    @app.exception_handler(DiffRegError)
    async def domain_error(request: Request, exc: DiffRegError) -> JSONResponse:
        headers = {"Retry-After": "1"} if exc.status in (429, 503) else None
        metrics.errors.labels(exc.type_).inc()
        return problem(request, exc.status, exc.type_, exc.title, exc.detail, headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        detail = "; ".join(f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in exc.errors())
        metrics.errors.labels("invalid-input").inc()
        return problem(request, 422, "invalid-input", "Invalid input", detail)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 405:   # RFC 9110: Allow lists every method of the resource, over all its routes
            headers["Allow"] = ", ".join(sorted(_allowed_methods(app, request.scope)))
        return problem(request, exc.status_code, f"http-{exc.status_code}", str(exc.detail), str(exc.detail),
                       headers)

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error", extra={"request_id": getattr(request.state, "request_id", "")})
        metrics.errors.labels("internal").inc()
        return problem(request, 500, "internal", "Internal error", "unexpected server error; see logs with request_id")

    app.openapi = lambda: _openapi_with_problems(app)                 # type: ignore[method-assign]
    return app


def _allowed_methods(app: FastAPI, scope: dict[str, Any]) -> set[str]:
    """Methods the OpenAPI document lists for the requested path (several routes may share one path)."""
    path = scope.get("path", "")
    out: set[str] = set()
    for template, ops in app.openapi().get("paths", {}).items():
        if re.fullmatch(re.sub(r"\\{[^/]+?\\}", "[^/]+", re.escape(template)), path):
            out |= {m.upper() for m in ops}
    return out | ({"HEAD"} if "GET" in out else set())


def _openapi_with_problems(app: FastAPI) -> dict[str, Any]:
    """Errors are answered as application/problem+json with the Problem schema: say so in the document
    (FastAPI would list them as application/json, and its default 422 as HTTPValidationError)."""
    if app.openapi_schema:
        return app.openapi_schema
    from fastapi.openapi.utils import get_openapi
    spec = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    spec.setdefault("components", {}).setdefault("schemas", {})["Problem"] = Problem.model_json_schema()
    for path in spec.get("paths", {}).values():
        for op in path.values():
            for code, resp in op.get("responses", {}).items():
                if code[:1] in ("4", "5"):
                    resp["content"] = {PROBLEM: {"schema": {"$ref": "#/components/schemas/Problem"}}}
    app.openapi_schema = spec
    return spec
