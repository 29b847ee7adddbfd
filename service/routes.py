"""HTTP routes: /healthz /readyz /models /metrics /register /jobs. Wiring only; the work is in service.pipeline,
admission and cancellation in service.execution."""
from __future__ import annotations

import asyncio
import json
import logging
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartParser

from service.errors import BadInput, DiffRegError, TooLarge
from service.execution import Busy, Cancelled, CancelToken, Executor
from service.jobs import JobStore
from service.metrics import Metrics
from service.pipeline import Progress, Prior, RegistrationPipeline, RegistrationResult
from service.pipeline.image_to_cloud import ImageToCloudPipeline, ImageToCloudResult
from service.pipeline.images import Intrinsics, check_depth, check_intrinsics, decode_depth, decode_image
from service.pipeline.nonrigid import NonRigidPipeline, NonRigidResult
from service.pipeline.parse import (apply_units, check_geometry, parse_cloud, parse_cloud_colors, parse_points_json,
                                    scale_warning)
from service.schemas import (ImageToCloudResponse, NonRigidResponse, Problem, RegisterJSON, RegisterOptions,
                             RegisterResponse, image_to_cloud_response, nonrigid_response, register_response)
from service.settings import Settings

log = logging.getLogger("diffreg")
router = APIRouter()


def _pipeline(request: Request) -> RegistrationPipeline:
    p = getattr(request.app.state, "pipeline", None)
    if p is None:
        raise Busy("the model is not loaded yet")
    return p


def _nonrigid(request: Request) -> NonRigidPipeline:
    _pipeline(request)                                 # not ready yet: 503 as for the rigid mode
    p = getattr(request.app.state, "nonrigid", None)
    if p is None:
        raise BadInput("mode=nonrigid is not available on this server: it has no non-rigid model "
                       "(DIFFREG_NONRIGID_MODEL_DIR)", field="mode")
    return p


def _image_to_cloud(request: Request) -> ImageToCloudPipeline:
    _pipeline(request)                                 # not ready yet: 503 as for the rigid mode
    p = getattr(request.app.state, "image_to_cloud", None)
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
    nr = getattr(request.app.state, "nonrigid", None)
    modes = {"rigid": _model_ref(p), **({"nonrigid": _model_ref(nr)} if nr is not None else {})}
    i2c = getattr(request.app.state, "image_to_cloud", None)
    return {"status": "ready", "model": _model_ref(p), "modes": modes,
            **({"image_to_cloud": i2c.info()} if i2c is not None else {})}


@router.get("/models", summary="Manifest metadata of the loaded model(s)")
def models(request: Request) -> dict[str, Any]:
    nr = getattr(request.app.state, "nonrigid", None)
    i2c = getattr(request.app.state, "image_to_cloud", None)
    out: dict[str, Any] = {"models": [{"mode": "rigid", **_pipeline(request).info()},
                                      *([{"mode": "nonrigid", **nr.info()}] if nr is not None else [])]}
    if i2c is not None:   # RGB-D runs on the rigid model above; RGB only on its own model, when there is one
        routes = {"depth": i2c.mono, "matching": i2c.i2c}
        out["image_to_cloud"] = {"rgbd": {"model": _model_ref(i2c.rigid), "mode": "rigid"},
                                 "rgb": None if not i2c.rgb_available else
                                 {"mode": "image_to_cloud", **routes[i2c.rgb_routes()[0]].info(),  # type: ignore[union-attr]
                                  "routes": {r: routes[r].info() for r in i2c.rgb_routes()}}}  # type: ignore[union-attr]
    return out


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
# The body is already in memory (capped by _read_body): keep file parts there too instead of spooling parts
# over 1 MiB to a temporary file, which fails on a read-only or full /tmp (found by tests/test_faults.py).
MultiPartParser.spool_max_size = 1 << 40


def _parse_json(body: bytes, settings: Settings, limits: dict[str, int]
                ) -> tuple[np.ndarray, np.ndarray, RegisterOptions]:
    try:
        raw = json.loads(body)
    except ValueError as e:
        raise BadInput(f"request body is not valid JSON: {e}") from None
    if not isinstance(raw, dict):
        raise BadInput("JSON body must be an object with 'source' and 'target'")
    if raw.get("mode") == "image_to_cloud":
        raise BadInput("mode=image_to_cloud takes multipart/form-data: files image (PNG / JPEG), cloud and optional "
                       "depth (16-bit PNG), and a form field intrinsics; a JSON body cannot carry images",
                       field="mode")
    for name in _FORM_FILES:   # check sizes before pydantic builds millions of floats
        v = raw.get(name)
        if isinstance(v, list) and len(v) > settings.max_points:
            raise TooLarge(f"{name}: {len(v)} points; the limit is {settings.max_points}")
    try:
        req = RegisterJSON.model_validate(raw)
    except ValidationError as e:
        raise BadInput(validation_detail(e)) from None
    src = parse_points_json(req.source, field="source", **limits)
    ref = parse_points_json(req.target, field="target", **limits)
    return src, ref, RegisterOptions(**req.model_dump(exclude={"source", "target"}))


@dataclass
class ImageToCloudInputs:
    """A parsed mode=image_to_cloud request (cloud in the request's units)."""

    image: np.ndarray                   # (H, W, 3) uint8
    depth: np.ndarray | None            # (H, W) uint16, registered to the image
    cloud: np.ndarray                   # (n, 3) float64
    intrinsics: Intrinsics
    opts: RegisterOptions
    warnings: list[str] = field(default_factory=list)
    cloud_colors: np.ndarray | None = None  # (n, 3) RGB in [0, 1] when the cloud file has them (PLY)


_I2C_FILES = ("image", "cloud", "depth")


def decode_i2c(image: bytes, depth: bytes | None, cloud: bytes, cloud_name: str | None, opts: RegisterOptions,
                settings: Settings, limits: dict[str, int]) -> ImageToCloudInputs:
    """Decode and cross-check the uploads of an image-to-cloud request (worker thread: decoding takes a while)."""
    img, notes = decode_image(image, field="image", max_pixels=settings.max_image_pixels)
    h, w = img.shape[:2]
    k = check_intrinsics(opts.intrinsics, w, h)
    dep = None
    if depth is not None:
        dep = decode_depth(depth, field="depth", max_pixels=settings.max_image_pixels)
        check_depth(dep, img.shape, settings.min_points)
    pts, colors = parse_cloud_colors(cloud, cloud_name, field="cloud", **limits)
    return ImageToCloudInputs(img, dep, pts, k, opts, notes, colors)


async def _parse_i2c_form(files: dict[str, UploadFile], fields: dict[str, Any], settings: Settings,
                          limits: dict[str, int]) -> ImageToCloudInputs:
    for name in ("image", "cloud"):
        if name not in files:
            if name in fields:
                raise BadInput(f"{name!r} must be an uploaded file (curl -F {name}=@file)", field=name)
            raise BadInput(f"mode=image_to_cloud: missing file field {name!r}; send -F image=@rgb.png "
                           "-F cloud=@cloud.ply [-F depth=@depth.png] -F intrinsics='{\"fx\": ..}'", field=name)
    if "depth" in fields:
        raise BadInput("'depth' must be an uploaded file (curl -F depth=@depth.png)", field="depth")
    extra = set(files) - set(_I2C_FILES)
    if extra:
        raise BadInput(f"unknown file field(s) {sorted(extra)} for mode=image_to_cloud; expected image, cloud and "
                       "optional depth", field="mode")
    try:
        opts = RegisterOptions.model_validate({k: _form_value(k, v) for k, v in fields.items()})
    except ValidationError as e:
        raise BadInput(validation_detail(e)) from None
    data = {name: await files[name].read() for name in files}
    return await run_in_threadpool(decode_i2c, data["image"], data.get("depth"), data["cloud"],
                                   files["cloud"].filename, opts, settings, limits)


async def _parse_request(request: Request, settings: Settings
                         ) -> tuple[np.ndarray, np.ndarray, RegisterOptions] | ImageToCloudInputs:
    body = await _read_body(request, int(settings.max_upload_mb * 1024 * 1024))
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    limits = {"max_points": settings.max_points, "min_points": settings.min_points}
    if ctype == "application/json":   # json + pydantic on big arrays take a while: off the event loop
        return await run_in_threadpool(_parse_json, body, settings, limits)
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
        if fields.get("mode") == "image_to_cloud":
            return await _parse_i2c_form(files, fields, settings, limits)
        if "source" not in files and "target" not in files and {"image", "cloud"} & set(files):
            raise BadInput("files image / cloud / depth are for mode=image_to_cloud: add -F mode=image_to_cloud",
                           field="mode")
        for name in _FORM_FILES:
            if name not in files:
                if name in fields:
                    raise BadInput(f"{name!r} must be an uploaded file (curl -F {name}=@file.ply)")
                raise BadInput(f"missing file field {name!r}; send -F source=@a.ply -F target=@b.ply")
        extra = set(files) - set(_FORM_FILES)
        if extra:
            raise BadInput(f"unknown file field(s) {sorted(extra)}; expected {list(_FORM_FILES)}")
        try:
            opts = RegisterOptions.model_validate({k: _form_value(k, v) for k, v in fields.items()})
        except ValidationError as e:
            raise BadInput(validation_detail(e)) from None
        clouds = []
        for name in _FORM_FILES:
            data = await files[name].read()
            clouds.append(await run_in_threadpool(parse_cloud, data, files[name].filename, field=name, **limits))
        return clouds[0], clouds[1], opts
    raise BadInput(f"unsupported Content-Type {ctype or '(none)'!r}; use multipart/form-data or application/json")


_JSON_FIELDS = ("init", "gravity")


def _form_value(key: str, value: str) -> Any:
    """Form fields are strings; init and gravity are JSON arrays inside them, intrinsics a JSON object."""
    if value == "":
        return None
    if key == "intrinsics":
        try:
            return json.loads(value)
        except ValueError:
            raise BadInput(f"intrinsics: not a JSON object {{\"fx\": .., \"fy\": .., \"cx\": .., \"cy\": ..}}: "
                           f"{value[:80]!r}", field="intrinsics") from None
    if key in _JSON_FIELDS:
        try:
            return json.loads(value)
        except ValueError:
            raise BadInput(f"{key}: not a JSON array: {value[:80]!r}") from None
    return value


def validation_detail(e: ValidationError) -> str:
    parts = []
    for err in e.errors():
        loc = ".".join(str(x) for x in err["loc"]) or "body"
        msg = "unknown field" if err["type"] == "extra_forbidden" else err["msg"]
        parts.append(f"{loc}: {msg}")
    return "; ".join(parts)


REGISTER_DOC = """Register two point clouds: rigid (default) or, with `mode=nonrigid`, a deforming pair.

Send **multipart/form-data** with files `source` and `target` (PLY ascii/binary, PCD, XYZ/TXT/CSV, NPY/NPZ;
gzip allowed; metres) and optional form fields `num_steps`, `seed`, `voxel_size`, `refine`, `num_hypotheses`, `return_steps`;
or an **application/json** body `{"source": [[x, y, z], ...], "target": [...], ...options}`.

The answer's `transformation` maps source points into the target frame (p_target = R p_source + t).
With `mode=nonrigid` the answer also carries `flow` (one vector per source point) and the correspondences it
was interpolated from; `transformation` is then the best-fit rigid part.

With `mode=image_to_cloud` send files `image` (PNG / JPEG RGB), `cloud` (any cloud format above) and, optional,
`depth` (16-bit PNG registered to the image), with form fields `intrinsics` (JSON `{"fx", "fy", "cx", "cy"}`,
pixels) and `depth_scale` (default 1000: millimetres). The answer's `transformation` is then the camera pose
T_cloud_to_camera (p_cam = R p_cloud + t), with 2-D/3-D correspondences and reprojection errors. Without
`depth` the server needs its RGB-only image-to-cloud model (422 otherwise)."""


_REGISTER_RESPONSES: dict[int | str, dict[str, Any]] = {
    413: {"model": Problem}, 422: {"model": Problem}, 429: {"model": Problem, "description": "queue full (Retry-After)"},
    503: {"model": Problem, "description": "no worker free in time, or not ready (Retry-After)"},
    504: {"model": Problem, "description": "deadline (timeout_ms) passed; the work was stopped"}}
def _inline_defs(schema: dict[str, Any]) -> dict[str, Any]:
    """A pydantic JSON schema with its ``$defs`` (nested models: intrinsics) inlined, so the request-body schema
    is self-contained inside the OpenAPI document."""
    defs = schema.pop("$defs", {})

    def walk(node: Any) -> Any:
        if isinstance(node, dict):
            ref = node.get("$ref", "")
            if ref.startswith("#/$defs/"):
                return walk(dict(defs[ref.split("/")[-1]]))
            return {k: walk(v) for k, v in node.items()}
        if isinstance(node, list):
            return [walk(v) for v in node]
        return node
    return walk(schema)


_I2C_FORM = {"type": "object", "title": "image to cloud (mode=image_to_cloud)",
              "required": ["mode", "image", "cloud", "intrinsics"], "properties": {
                  "mode": {"type": "string", "enum": ["image_to_cloud"]},
                  "image": {"type": "string", "format": "binary", "description": "PNG or JPEG, 8-bit RGB"},
                  "cloud": {"type": "string", "format": "binary", "description": "the point cloud (any format "
                            "of source / target), metres unless units says otherwise"},
                  "depth": {"type": "string", "format": "binary", "description": "optional single-channel 16-bit "
                            "PNG registered to the image (same size and intrinsics); 0 = invalid"},
                  "intrinsics": {"type": "string", "description": "JSON {\"fx\": .., \"fy\": .., \"cx\": .., "
                                 "\"cy\": ..}, pixels of the uploaded image"},
                  "depth_scale": {"type": "number", "exclusiveMinimum": 0, "description": "depth / depth_scale = "
                                  "metres (default 1000)"},
                  "rgb_route": {"type": "string", "enum": ["auto", "depth", "matching"], "description": "without "
                                "depth: predicted depth + 3-D registration, or 2-D / 3-D matches + PnP"},
                  "units": {"type": "string", "enum": ["m", "cm", "mm"]},
                  "num_steps": {"type": "integer", "minimum": 1, "maximum": 100}, "seed": {"type": "integer"},
                  "num_hypotheses": {"type": "integer", "minimum": 1, "maximum": 16},
                  "voxel_size": {"type": "number"}, "refine": {"type": "boolean"},
                  "timeout_ms": {"type": "integer", "minimum": 100}}}
_REGISTER_BODY = {"requestBody": {"required": True, "content": {
    "multipart/form-data": {"schema": {"oneOf": [{"type": "object", "title": "two point clouds (mode=rigid, "
                                                  "nonrigid)", "required": ["source", "target"], "properties": {
        "source": {"type": "string", "format": "binary"}, "target": {"type": "string", "format": "binary"},
        "mode": {"type": "string", "enum": ["rigid", "nonrigid"]}, "return_warped": {"type": "boolean"},
        "match_threshold": {"type": "number", "minimum": 0, "maximum": 1},
        "num_steps": {"type": "integer", "minimum": 1, "maximum": 100}, "seed": {"type": "integer"},
        "voxel_size": {"type": "number"}, "refine": {"type": "boolean"},
        "units": {"type": "string", "enum": ["m", "cm", "mm"]},
        "dof": {"type": "integer", "enum": [6, 4, 3]}, "gravity": {"type": "string", "description": "JSON [x, y, z]"},
        "init": {"type": "string", "description": "JSON 4x4"}, "trust_radius": {"type": "number"},
        "trust_angle": {"type": "number"},
        "num_hypotheses": {"type": "integer", "minimum": 1, "maximum": 16},
        "timeout_ms": {"type": "integer", "minimum": 100},
        "return_steps": {"type": "boolean"}}}, _I2C_FORM]}},
    "application/json": {"schema": _inline_defs(RegisterJSON.model_json_schema()),
                         "example": {"source": [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], ["..."]],
                                     "target": [[0.0, 0.0, 0.0], ["..."]], "num_hypotheses": 3}},
}}}


def _model_ref(pipeline: RegistrationPipeline | NonRigidPipeline | ImageToCloudPipeline) -> dict[str, str]:
    return {"name": pipeline.manifest.model_name, "version": pipeline.manifest.version}


AnyPipeline = RegistrationPipeline | NonRigidPipeline | ImageToCloudPipeline
AnyResult = RegistrationResult | NonRigidResult | ImageToCloudResult
Call = Callable[[CancelToken], AnyResult]


UNIT_M = {"m": 1.0, "cm": 0.01, "mm": 0.001}


def _budget(opts: RegisterOptions, settings: Settings) -> tuple[int, int | None, float]:
    """Check the request's num_steps / num_hypotheses against the limits (422) -> (K chains, the K to escalate
    to or None, timeout in seconds). A K the caller names is kept: escalation is for requests that name none."""
    if opts.num_steps is not None and opts.num_steps > settings.max_num_steps:
        raise BadInput(f"num_steps {opts.num_steps} exceeds the limit {settings.max_num_steps}")
    if opts.num_hypotheses is not None and opts.num_hypotheses > settings.max_hypotheses:
        raise BadInput(f"num_hypotheses {opts.num_hypotheses} exceeds the limit {settings.max_hypotheses}")
    k_hyp = opts.num_hypotheses or settings.default_hypotheses
    escalate = None if opts.num_hypotheses else settings.escalate_hypotheses
    return k_hyp, escalate, opts.timeout_ms / 1000.0 if opts.timeout_ms else settings.request_timeout_s


def image_to_cloud_call(pipeline: ImageToCloudPipeline, inp: ImageToCloudInputs, settings: Settings
                        ) -> tuple[Callable[[Progress], ImageToCloudResult], float, list[str]]:
    """Check a decoded image-to-cloud request against ``pipeline`` and the limits -> (call(progress) that runs it,
    timeout in seconds, warnings). Shared by POST /register and the CLI, so both answer the same."""
    opts = inp.opts
    if inp.depth is None and not pipeline.rgb_available:
        raise BadInput("mode=image_to_cloud without depth needs the RGB-only image-to-cloud model, which this server "
                       "does not have (DIFFREG_DEPTH_MODEL_DIR, DIFFREG_I2C_MODEL_DIR): send the 'depth' file too "
                       "(16-bit PNG registered to "
                       "the image, depth_scale units per metre)", field="depth")
    cloud = apply_units(inp.cloud, opts.units)
    check_geometry(cloud, "cloud")
    warnings = list(inp.warnings)
    w = scale_warning(cloud)
    if w:
        warnings.append(f"cloud: {w}")
    k_hyp, escalate, timeout_s = _budget(opts, settings)
    f_m = UNIT_M[opts.units]
    depth_scale = 1000.0 if opts.depth_scale is None else float(opts.depth_scale)

    def call_i2c(progress: Progress) -> ImageToCloudResult:
        r = pipeline.register(inp.image, cloud, inp.intrinsics, inp.depth, depth_scale, num_steps=opts.num_steps,
                              seed=opts.seed, num_hypotheses=k_hyp, refine=opts.refine, voxel_size=opts.voxel_size,
                              progress=progress, escalate_to=escalate, rgb_route=opts.rgb_route,
                              cloud_colors=inp.cloud_colors)
        r.transformation[:3, 3] /= f_m                                     # back in the cloud's units
        return r
    return call_i2c, timeout_s, warnings


def _prepare_image_to_cloud(request: Request, inp: ImageToCloudInputs, settings: Settings
                            ) -> tuple[ImageToCloudPipeline, Call, RegisterOptions, float, list[str]]:
    pipeline = _image_to_cloud(request)
    call, timeout_s, warnings = image_to_cloud_call(pipeline, inp, settings)
    return pipeline, lambda token: call(token.check), inp.opts, timeout_s, warnings


async def _prepare_call(request: Request) -> tuple[AnyPipeline, Call, RegisterOptions, float, list[str]]:
    """Parse and check the request: -> (pipeline, call(token), options, timeout in seconds, warnings)."""
    settings: Settings = request.app.state.settings
    _pipeline(request)
    parsed = await _parse_request(request, settings)
    if isinstance(parsed, ImageToCloudInputs):
        return _prepare_image_to_cloud(request, parsed, settings)
    src, ref, opts = parsed
    pipeline: RegistrationPipeline | NonRigidPipeline = \
        _nonrigid(request) if opts.mode == "nonrigid" else _pipeline(request)
    src, ref = apply_units(src, opts.units), apply_units(ref, opts.units)
    warnings = []
    for name, pts in (("source", src), ("target", ref)):
        check_geometry(pts, name)                                          # identical / colinear -> 422
        w = scale_warning(pts)
        if w:
            warnings.append(f"{name}: {w}")
    k_hyp, escalate, timeout_s = _budget(opts, settings)

    f_m = UNIT_M[opts.units]
    if isinstance(pipeline, NonRigidPipeline):
        nonrigid = pipeline

        def call_nonrigid(token: CancelToken) -> NonRigidResult:
            r = nonrigid.register(src, ref, num_steps=opts.num_steps, seed=opts.seed,
                                  match_threshold=opts.match_threshold, progress=token.check)
            r.flow = (r.flow / f_m).astype(np.float32)                     # back in the caller's units
            r.transformation[:3, 3] /= f_m
            if opts.return_warped:
                r.warped_source = src / f_m + r.flow
            return r
        return pipeline, call_nonrigid, opts, timeout_s, warnings

    init = None
    if opts.init is not None:
        init = np.asarray(opts.init, dtype=np.float64)
        init[:3, 3] *= f_m                                                 # to metres, like the clouds
    prior = Prior(dof=str(opts.dof), gravity=None if opts.gravity is None else np.asarray(opts.gravity, np.float64),
                  init=init, trust_radius=None if opts.trust_radius is None else opts.trust_radius * f_m,
                  trust_angle=opts.trust_angle)

    def call(token: CancelToken) -> RegistrationResult:
        r = pipeline.register(src, ref, num_steps=opts.num_steps, seed=opts.seed, voxel_size=opts.voxel_size,
                              refine=opts.refine, num_hypotheses=k_hyp, progress=token.check, prior=prior,
                              escalate_to=escalate)
        if opts.units != "m":                                              # translations back in the caller's units
            f = UNIT_M[opts.units]
            for t in [r.transformation, *r.step_transformations, *(h.transformation for h in r.hypotheses)]:
                t[:3, 3] /= f
        return r
    return pipeline, call, opts, timeout_s, warnings


def _record(request: Request, result: AnyResult) -> None:
    m: Metrics = request.app.state.metrics
    m.observe_stages(result.timings_ms)
    if isinstance(result, RegistrationResult):
        m.ambiguity.observe(result.ambiguity)


def _respond(result: AnyResult, pipeline: AnyPipeline, rid: str, opts: RegisterOptions,
             warnings: list[str]) -> dict[str, Any]:
    if isinstance(result, ImageToCloudResult):
        return image_to_cloud_response(result, rid, warnings)
    if isinstance(result, NonRigidResult):
        return nonrigid_response(result, _model_ref(pipeline), rid, warnings)
    return register_response(result, _model_ref(pipeline), rid, opts.return_steps, warnings)


@router.post("/register", summary="Register two point clouds", description=REGISTER_DOC,
             response_model=RegisterResponse | NonRigidResponse | ImageToCloudResponse,
             response_model_exclude_none=True,
             responses=_REGISTER_RESPONSES,
             openapi_extra=_REGISTER_BODY)
async def register(request: Request) -> JSONResponse:
    ex: Executor = request.app.state.executor
    ex.admit()                      # 429 before reading a byte of the body: rejections stay cheap under load
    try:
        pipeline, call, opts, timeout_s, warnings = await _prepare_call(request)
    except BaseException:
        ex.withdraw()
        raise
    token = CancelToken(deadline=time.monotonic() + timeout_s)
    result = await ex.run(lambda: call(token), token, watch=request.is_disconnected)
    rid = request.state.request_id
    _record(request, result)
    log.info("registered", extra={"request_id": rid, "timings_ms": result.timings_ms,
                                  "num_superpoints": result.num_superpoints})
    return JSONResponse(_respond(result, pipeline, rid, opts, warnings))


@router.post("/jobs", status_code=202, summary="Start an async registration (same body as /register)",
             responses={202: {"description": "accepted; poll the Location"}, **_REGISTER_RESPONSES},
             openapi_extra=_REGISTER_BODY)
async def create_job(request: Request) -> JSONResponse:
    pipeline, call, opts, _, warnings = await _prepare_call(request)   # jobs: no deadline; DELETE cancels them
    store: JobStore = request.app.state.jobs
    ex: Executor = request.app.state.executor
    job = store.create()
    rid = request.state.request_id

    async def work() -> None:
        try:
            ex.admit(bounded=False)
            job.status = "running"
            result = await ex.run(lambda: call(job.token), job.token, wait_forever=True)
            _record(request, result)
            job.result, job.status = _respond(result, pipeline, rid, opts, warnings), "succeeded"
        except DiffRegError as e:
            job.status = "cancelled" if isinstance(e, Cancelled) else "failed"
            job.error = {"type": f"https://diffreg.dev/problems/{e.type_}", "title": e.title, "status": e.status,
                         "detail": e.detail, "request_id": rid}
        except Exception:                         # noqa: BLE001 - a job must end in a state, never vanish
            log.exception("job failed", extra={"request_id": rid})
            job.status = "failed"
            job.error = {"type": "https://diffreg.dev/problems/internal", "title": "Internal error", "status": 500,
                         "detail": "unexpected error; see logs with request_id", "request_id": rid}
        finally:
            job.finished = time.time()

    job.task = asyncio.get_running_loop().create_task(work())
    return JSONResponse(job.view(), status_code=202, headers={"Location": f"/jobs/{job.id}"})


@router.get("/jobs/{job_id}", summary="Status, progress and result of an async job",
            responses={404: {"model": Problem}})
def get_job(job_id: str, request: Request) -> dict[str, Any]:
    return request.app.state.jobs.get(job_id).view()


@router.delete("/jobs/{job_id}", summary="Cancel (if running) and forget a job", responses={404: {"model": Problem}})
def delete_job(job_id: str, request: Request) -> dict[str, Any]:
    job = request.app.state.jobs.delete(job_id)
    return {"id": job.id, "status": job.status if job.finished is not None else "cancelled", "deleted": True}


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
def metrics(request: Request) -> Response:
    m: Metrics = request.app.state.metrics
    for status, n in request.app.state.jobs.counts().items():
        m.jobs.labels(status).set(n)
    return Response(m.render(), media_type=m.content_type)
