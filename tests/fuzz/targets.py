"""Fuzz targets: one per parser format, each ``TARGETS[name](data: bytes) -> None``.

A target feeds the bytes to the parser (``parse_cloud`` with a filename of that format, or
``parse_points_json`` after ``json.loads``) and checks the contract: a float64 (n, 3) finite C-contiguous
array within the limits, or a ``DiffRegError`` with a 4xx status.  Anything else escapes (an AssertionError
for a bad result, the stray exception itself otherwise) and the fuzzer records a crash.  The production
safety net that turns stray exceptions into BadInput is switched off by ``disable_safety_net()``.
The ``gzip`` and ``npz`` targets read a mode byte first (see ``_WRAPPERS``).

The limits are small (``MAX_POINTS``) so that the fuzzer's memory stays bounded; ``-rss_limit_mb`` catches
inputs that still allocate far more than their size.
"""
from __future__ import annotations

import json
from typing import Callable

MAX_POINTS = 100_000
MIN_POINTS = 3
DECOMPRESS_LIMIT = 16 * 1024 * 1024

# target -> (filename given to parse_cloud, corpus folder); "json" goes through parse_points_json
FORMATS: dict[str, str | None] = {
    "ply": "cloud.ply", "pcd": "cloud.pcd", "text": "cloud.xyz", "csv": "cloud.csv", "npy": "cloud.npy",
    "npz": "cloud.npz", "las": "cloud.las", "gzip": "cloud.ply.gz", "sniff": None, "json": None,
}


def disable_safety_net() -> None:
    from service.pipeline import parse

    parse._SAFETY_NET = False


def _check(out: object) -> None:
    import numpy as np

    assert isinstance(out, np.ndarray), type(out)
    assert out.dtype == np.float64 and out.ndim == 2 and out.shape[1] == 3, (out.dtype, out.shape)
    assert out.flags.c_contiguous and bool(np.isfinite(out).all())
    assert MIN_POINTS <= out.shape[0] <= MAX_POINTS, out.shape


def make_target(name: str) -> Callable[[bytes], None]:
    from service.errors import DiffRegError
    from service.pipeline.parse import parse_cloud, parse_cloud_colors, parse_points_json

    if name == "json":
        def one_json(data: bytes) -> None:
            try:
                value = json.loads(data)
            except (ValueError, RecursionError):
                return
            try:
                out = parse_points_json(value, field="source", max_points=MAX_POINTS, min_points=MIN_POINTS)
            except DiffRegError as e:
                assert 400 <= e.status < 500 and e.detail, repr(e)
                return
            _check(out)
        return one_json

    filename = FORMATS[name]
    wrap = _WRAPPERS.get(name)

    def one(data: bytes) -> None:
        if wrap is not None:                      # first byte: 0 = the bytes as they are, 1 = wrapped by us
            if not data:
                return
            data = wrap(data[1:]) if data[0] & 1 else data[1:]
        try:
            if name == "ply":                     # the colour path too (parse_cloud is this without colours)
                out, colors = parse_cloud_colors(data, filename, field="source", max_points=MAX_POINTS,
                                                 min_points=MIN_POINTS, max_decompressed_bytes=DECOMPRESS_LIMIT)
            else:
                out = parse_cloud(data, filename, field="source", max_points=MAX_POINTS, min_points=MIN_POINTS,
                                  max_decompressed_bytes=DECOMPRESS_LIMIT)
                colors = None
        except DiffRegError as e:
            assert 400 <= e.status < 500 and e.detail, repr(e)
            return
        _check(out)
        if colors is not None:
            import numpy as np
            assert colors.dtype == np.float64 and colors.shape == out.shape, (colors.dtype, colors.shape)
            assert bool(np.isfinite(colors).all()) and colors.min() >= 0.0 and colors.max() <= 1.0
    return one


def _gzip(payload: bytes) -> bytes:
    import gzip

    return gzip.compress(payload, compresslevel=1, mtime=0)


def _npz(payload: bytes) -> bytes:
    import io
    import zipfile

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("points.npy", payload)
    return buf.getvalue()


#: gzip and zip carry CRCs that byte mutations almost never keep valid; in wrapped mode the fuzzer mutates
#: the content and the target packs it, so the inner parsers behind gzip / NPZ get fuzzed too
_WRAPPERS: dict[str, Callable[[bytes], bytes]] = {"gzip": _gzip, "npz": _npz}

TARGETS = tuple(FORMATS)
