"""The browser viewer (``GET /``, files under ``/static``) and ``POST /register.png``.

The page is plain HTML + JS modules in ``service/static`` (three.js vendored under ``static/vendor/three``, no
build step, nothing fetched from a CDN). It posts to ``/register`` like any client and draws the answer.
``/register.png`` takes the same body as ``/register`` and answers a picture of the result (service.render).
"""
from __future__ import annotations

import inspect
import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile

from service.errors import BadInput, DiffRegError
from service.pipeline.parse import apply_units
from service.execution import CancelToken, Executor
from service.routes import _REGISTER_BODY, _REGISTER_RESPONSES, _parse_request, _prepare_call, _record

log = logging.getLogger("diffreg")
STATIC_DIR = Path(__file__).resolve().with_name("static")
router = APIRouter()
#: mounted at /static by service.main; check_dir=False so a wheel installed without the static files still starts
static = StaticFiles(directory=STATIC_DIR, check_dir=False)


class ViewerMissing(DiffRegError):
    status = 404
    type_ = "not-found"
    title = "Not found"


class RenderUnavailable(DiffRegError):
    status = 501
    type_ = "render-unavailable"
    title = "PNG rendering unavailable"


@router.get("/", include_in_schema=False)
def index() -> FileResponse:
    page = STATIC_DIR / "index.html"
    if not page.is_file():
        raise ViewerMissing(f"the viewer page is not installed ({page} is missing); the API is under /docs")
    return FileResponse(page, media_type="text/html", headers={"Cache-Control": "no-cache"})


def _clouds_of(call: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """The (source, target) arrays, in metres, that a prepared call will register (free variables ``src`` and
    ``ref`` of the closure ``service.routes._prepare_call`` returns), or None when its shape has changed."""
    try:
        free = inspect.getclosurevars(call).nonlocals
    except TypeError:
        return None
    src, ref = free.get("src"), free.get("ref")
    if isinstance(src, np.ndarray) and isinstance(ref, np.ndarray):
        return src, ref
    return None


async def _reparse(request: Request, units: str) -> tuple[np.ndarray, np.ndarray]:
    """Fallback for ``_clouds_of``: parse the (already read and cached) body a second time, -> metres."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "multipart/form-data":
        for value in (await request.form()).values():
            if isinstance(value, UploadFile):
                await value.seek(0)
    src, ref, _ = await _parse_request(request, request.app.state.settings)
    return apply_units(src, units), apply_units(ref, units)


def _metres_per_unit(units: str) -> float:
    return float(apply_units(np.ones((1, 3)), units)[0, 0])


_PNG_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"content": {"image/png": {}}, "description": "the picture; the 4x4 transformation is in the "
          "X-Transformation header (JSON); X-Fitness, X-Ambiguity and (with a calibrated model) X-Status, "
          "X-Confidence as in the JSON answer"},
    501: {"description": "matplotlib is not installed"},
    **_REGISTER_RESPONSES}


@router.post("/register.png", summary="Register two point clouds and answer a picture of the result",
             description="Same body as `/register`. Answers `image/png`: source (orange) and target (blue) seen "
                         "along the target's least-spread axis, before and after the transformation.",
             response_class=Response, responses=_PNG_RESPONSES, openapi_extra=_REGISTER_BODY)
async def register_png(request: Request, width: int = Query(800, ge=64, le=4096, description="pixels"),
                       height: int = Query(600, ge=64, le=4096, description="pixels")) -> Response:
    try:
        from service.render import render_png
    except ImportError as e:   # matplotlib is in the service extra; a hand-made environment may lack it
        raise RenderUnavailable(f"rendering needs matplotlib ({e})") from None
    ex: Executor = request.app.state.executor
    ex.admit()                      # as /register: 429 before the body is read
    try:
        # (pipeline, call, options, timeout_s[, warnings])
        _, call, opts, timeout_s, *rest = await _prepare_call(request)
        if getattr(opts, "mode", "rigid") != "rigid":
            raise BadInput(f"/register.png draws rigid registrations only; send mode={getattr(opts, 'mode', '')} to /register",
                           field="mode")
        units = getattr(opts, "units", "m")
        clouds = _clouds_of(call) or await _reparse(request, units)
    except BaseException:
        ex.withdraw()
        raise
    warnings: list[str] = list(rest[0]) if rest else []
    token = CancelToken(deadline=time.monotonic() + timeout_s)
    result = await ex.run(lambda: call(token), token, watch=request.is_disconnected)
    _record(request, result)
    # the clouds are in metres; the answer's translation is in the request's units: draw in metres
    t_m = result.transformation.copy()
    t_m[:3, 3] *= _metres_per_unit(units)
    png = await run_in_threadpool(render_png, clouds[0], clouds[1], t_m, width, height)
    log.info("registered (png)", extra={"request_id": request.state.request_id, "timings_ms": result.timings_ms,
                                        "num_superpoints": result.num_superpoints})
    headers = {"X-Transformation": json.dumps(result.transformation.tolist()),
               "X-Fitness": f"{result.fitness:.6f}", "X-Ambiguity": f"{result.ambiguity:.6f}",
               "Cache-Control": "no-store"}
    if getattr(result, "status", None) is not None:           # calibrated trust, when the model has one
        headers["X-Status"] = str(result.status)
    if getattr(result, "confidence", None) is not None:
        headers["X-Confidence"] = f"{result.confidence:.6f}"
    if warnings:
        headers["X-Warnings"] = json.dumps(warnings)          # ASCII (json escapes the rest)
    return Response(png, media_type="image/png", headers=headers)
