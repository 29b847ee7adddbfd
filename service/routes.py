"""HTTP routes: /healthz /readyz /models /register. Wiring only; the work is in service.pipeline."""
from __future__ import annotations

import json
import logging
import threading
from typing import Any

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile

from service.errors import BadInput, DiffRegError, TooLarge
from service.pipeline import RegistrationPipeline, RegistrationResult
from service.pipeline.parse import parse_cloud, parse_points_json
from service.schemas import Problem, RegisterJSON, RegisterOptions, RegisterResponse
from service.settings import Settings

log = logging.getLogger("diffreg")
router = APIRouter()


class Busy(DiffRegError):
    status = 503
    type_ = "overloaded"
    title = "Service overloaded"


def _pipeline(request: Request) -> RegistrationPipeline:
    p = getattr(request.app.state, "pipeline", None)
    if p is None:
        raise Busy("the model is not loaded yet")
    return p


@router.get("/healthz", summary="Liveness: the process answers")
def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/readyz", summary="Readiness: models loaded and contract-checked",
            responses={503: {"model": Problem}})
def readyz(request: Request) -> dict[str, Any]:
    p = _pipeline(request)
    return {"status": "ready", "model": {"name": p.manifest.model_name, "version": p.manifest.version}}


@router.get("/models", summary="Manifest metadata of the loaded model(s)")
def models(request: Request) -> dict[str, Any]:
    return {"models": [_pipeline(request).info()]}


async def _read_body(request: Request, limit: int) -> bytes:
    """The request body, refusing more than ``limit`` bytes before and while reading (413)."""
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            n = int(declared)
        except ValueError:
            raise BadInput(f"Content-Length {declared!r} is not an integer") from None
        if n > limit:
            raise TooLarge(f"request body is {n} bytes; the limit is {limit} bytes (DIFFREG_MAX_UPLOAD_MB)")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise TooLarge(f"request body exceeds the limit of {limit} bytes (DIFFREG_MAX_UPLOAD_MB)")
        chunks.append(chunk)
    body = b"".join(chunks)
    request._body = body  # lets Starlette's form parser reuse the bytes we already read
    return body


_FORM_FILES = ("source", "target")


async def _parse_request(request: Request, settings: Settings) -> tuple[np.ndarray, np.ndarray, RegisterOptions]:
    body = await _read_body(request, int(settings.max_upload_mb * 1024 * 1024))
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    limits = {"max_points": settings.max_points, "min_points": settings.min_points}
    if ctype == "application/json":
        try:
            raw = json.loads(body)
        except ValueError as e:
            raise BadInput(f"request body is not valid JSON: {e}") from None
        if not isinstance(raw, dict):
            raise BadInput("JSON body must be an object with 'source' and 'target'")
        for name in _FORM_FILES:   # check sizes before pydantic builds millions of floats
            v = raw.get(name)
            if isinstance(v, list) and len(v) > settings.max_points:
                raise TooLarge(f"{name}: {len(v)} points; the limit is {settings.max_points}")
        try:
            req = RegisterJSON.model_validate(raw)
        except ValidationError as e:
            raise BadInput(_validation_detail(e)) from None
        src = parse_points_json(req.source, field="source", **limits)
        ref = parse_points_json(req.target, field="target", **limits)
        return src, ref, RegisterOptions(**req.model_dump(exclude={"source", "target"}))
    if ctype == "multipart/form-data":
        try:
            form = await request.form(max_files=3, max_fields=16)  # one extra file gets a named error below
        except Exception as e:   # malformed multipart framing
            raise BadInput(f"malformed multipart body: {e}") from None
        files: dict[str, UploadFile] = {}
        fields: dict[str, Any] = {}
        for key, value in form.multi_items():
            if key in files or key in fields:
                raise BadInput(f"field {key!r} given more than once")
            if isinstance(value, UploadFile):
                files[key] = value
            else:
                fields[key] = value
        for name in _FORM_FILES:
            if name not in files:
                if name in fields:
                    raise BadInput(f"{name!r} must be an uploaded file (curl -F {name}=@file.ply)")
                raise BadInput(f"missing file field {name!r}; send -F source=@a.ply -F target=@b.ply")
        extra = set(files) - set(_FORM_FILES)
        if extra:
            raise BadInput(f"unknown file field(s) {sorted(extra)}; expected {list(_FORM_FILES)}")
        try:
            opts = RegisterOptions.model_validate({k: (None if v == "" else v) for k, v in fields.items()})
        except ValidationError as e:
            raise BadInput(_validation_detail(e)) from None
        clouds = []
        for name in _FORM_FILES:
            data = await files[name].read()
            clouds.append(await run_in_threadpool(parse_cloud, data, files[name].filename, field=name, **limits))
        return clouds[0], clouds[1], opts
    raise BadInput(f"unsupported Content-Type {ctype or '(none)'!r}; use multipart/form-data or application/json")


def _validation_detail(e: ValidationError) -> str:
    parts = []
    for err in e.errors():
        loc = ".".join(str(x) for x in err["loc"]) or "body"
        msg = "unknown field" if err["type"] == "extra_forbidden" else err["msg"]
        parts.append(f"{loc}: {msg}")
    return "; ".join(parts)


def _response(result: RegistrationResult, pipeline: RegistrationPipeline, request_id: str,
              return_steps: bool) -> dict[str, Any]:
    return RegisterResponse(
        transformation=result.transformation.tolist(), fitness=result.fitness, inlier_rmse=result.inlier_rmse,
        inlier_ratio=result.inlier_ratio,
        correspondences=[[int(a), int(b), round(float(c), 6)] for a, b, c in result.correspondences],
        num_correspondences=len(result.correspondences), num_superpoints=result.num_superpoints,
        num_steps=result.num_steps, seed=result.seed, voxel_size=result.voxel_size, refined=result.refined,
        hypotheses=[{"transformation": h.transformation.tolist(), "score": round(h.score, 6),
                     "inlier_ratio": round(h.inlier_ratio, 6), "num_inliers": h.num_inliers, "chain": h.chain}
                    for h in result.hypotheses],
        ambiguity=round(result.ambiguity, 6),
        step_transformations=[t.tolist() for t in result.step_transformations] if return_steps else None,
        timings_ms=result.timings_ms,
        model={"name": pipeline.manifest.model_name, "version": pipeline.manifest.version},
        request_id=request_id,
    ).model_dump(exclude_none=True)


REGISTER_DOC = """Register two point clouds (rigid).

Send **multipart/form-data** with files `source` and `target` (PLY ascii/binary, PCD, XYZ/TXT/CSV, NPY/NPZ;
gzip allowed; metres) and optional form fields `num_steps`, `seed`, `voxel_size`, `refine`, `num_hypotheses`, `return_steps`;
or an **application/json** body `{"source": [[x, y, z], ...], "target": [...], ...options}`.

The answer's `transformation` maps source points into the target frame (p_target = R p_source + t)."""


@router.post("/register", summary="Register two point clouds", description=REGISTER_DOC,
             response_model=RegisterResponse, response_model_exclude_none=True,
             responses={413: {"model": Problem}, 422: {"model": Problem}, 503: {"model": Problem}},
             openapi_extra={"requestBody": {"required": True, "content": {
                 "multipart/form-data": {"schema": {"type": "object", "required": ["source", "target"], "properties": {
                     "source": {"type": "string", "format": "binary"}, "target": {"type": "string", "format": "binary"},
                     "num_steps": {"type": "integer", "minimum": 1, "maximum": 100}, "seed": {"type": "integer"},
                     "voxel_size": {"type": "number"}, "refine": {"type": "boolean"},
                     "num_hypotheses": {"type": "integer", "minimum": 1, "maximum": 16},
                     "return_steps": {"type": "boolean"}}}},
                 "application/json": {"schema": RegisterJSON.model_json_schema(ref_template="#/components/schemas/{model}")},
             }}})
async def register(request: Request) -> JSONResponse:
    settings: Settings = request.app.state.settings
    pipeline = _pipeline(request)
    src, ref, opts = await _parse_request(request, settings)
    if opts.num_steps is not None and opts.num_steps > settings.max_num_steps:
        raise BadInput(f"num_steps {opts.num_steps} exceeds the limit {settings.max_num_steps}")
    if opts.num_hypotheses is not None and opts.num_hypotheses > settings.max_hypotheses:
        raise BadInput(f"num_hypotheses {opts.num_hypotheses} exceeds the limit {settings.max_hypotheses}")
    k_hyp = opts.num_hypotheses or settings.default_hypotheses
    sem: threading.BoundedSemaphore = request.app.state.slots
    acquired = await run_in_threadpool(sem.acquire, True, 30.0)
    if not acquired:
        raise Busy("all registration slots are busy; retry later")
    try:
        result = await run_in_threadpool(pipeline.register, src, ref, num_steps=opts.num_steps, seed=opts.seed,
                                         voxel_size=opts.voxel_size, refine=opts.refine, num_hypotheses=k_hyp)
    finally:
        sem.release()
    rid = request.state.request_id
    log.info("registered", extra={"request_id": rid, "timings_ms": result.timings_ms,
                                  "num_superpoints": result.num_superpoints})
    return JSONResponse(_response(result, pipeline, rid, opts.return_steps))
