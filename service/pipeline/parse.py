"""Robust point-cloud parsers: uploaded bytes (or a JSON value) -> ``(N, 3)`` float64 xyz.

Formats: PLY (ascii / binary little / big endian), PCD (ascii / binary / binary_compressed, LZF in pure
Python), whitespace- or comma-separated text (XYZ / TXT / CSV / PTS), NPY and NPZ (never pickled), LAS and
LAZ (``laspy`` with the ``lazrs`` backend, scale and offset applied in float64).  A gzip wrapper (bytes
starting ``1f 8b``) is removed transparently, with a hard cap on the decompressed size.

Contract of the public functions: every malformed input raises one of the ``service.errors`` exceptions
(:class:`BadInput`, :class:`UnsupportedFormat`, :class:`TooLarge`, :class:`TooFewPoints`) with a specific
``detail`` that names the upload (``field``), what was wrong and where.  Nothing else escapes: an
unexpected internal exception is logged and re-raised as :class:`BadInput` (see ``_SAFETY_NET``).

Point-count checks happen as early as possible: a header that declares more than ``max_points`` points
raises :class:`TooLarge` before its body is read.  Non-finite coordinates are an error everywhere except in
PCD, where organized clouds mark invalid points with NaN and PCL's convention is to drop them.

Pure helpers on parsed clouds, for the routes to call (they are not applied by ``parse_cloud``):
:func:`apply_units` (m / cm / mm -> metres), :func:`scale_warning` (an extent that suggests wrong units),
:func:`check_geometry` / :func:`is_planar` (degenerate clouds) and :func:`estimate_spacing` (median
nearest-neighbour distance, a default voxel size).
"""
from __future__ import annotations

import io
import logging
import math
import numbers
import re
import reprlib
import struct
import zipfile
import zlib
from dataclasses import dataclass
from types import ModuleType
from typing import Callable

import numpy as np

from service.errors import BadInput, DiffRegError, TooFewPoints, TooLarge, UnsupportedFormat

__all__ = [
    "SUPPORTED_FORMATS",
    "DEFAULT_MAX_POINTS",
    "UNITS",
    "parse_cloud",
    "parse_points_json",
    "sniff_format",
    "default_decompress_limit",
    "apply_units",
    "scale_warning",
    "check_geometry",
    "is_planar",
    "estimate_spacing",
]

log = logging.getLogger(__name__)

SUPPORTED_FORMATS: tuple[str, ...] = ("ply", "pcd", "xyz", "txt", "csv", "pts", "npy", "npz", "las", "laz")
TEXT_FORMATS: frozenset[str] = frozenset({"xyz", "txt", "csv", "pts"})
DEFAULT_MAX_POINTS = 5_000_000

#: gzip output budget per allowed point, and its floor.  256 bytes covers an ASCII PLY line with normals,
#: colours and a few scalar fields; configurable per call with ``max_decompressed_bytes``.
GZIP_BYTES_PER_POINT = 256
GZIP_MIN_LIMIT = 64 * 1024 * 1024

_GZIP_MAGIC = b"\x1f\x8b"
_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")
_LAS_MAGIC = b"LASF"
_SNIFF_BYTES = 64 * 1024
_HEADER_MAX = 1024 * 1024  # PLY / PCD headers larger than this are rejected
_CHUNK = 1024 * 1024

#: When True (production), an unexpected exception inside a parser becomes BadInput instead of a 500.  The
#: tests switch it off so that the fuzz loop proves the parsers themselves raise only service.errors.
_SAFETY_NET = True


def default_decompress_limit(max_points: int) -> int:
    """The default cap on gzip output for a given ``max_points``."""
    return max(GZIP_MIN_LIMIT, GZIP_BYTES_PER_POINT * max(int(max_points), 0))


# ------------------------------------------------------------------------------------------------------------
# context / error helpers
# ------------------------------------------------------------------------------------------------------------


@dataclass
class _Ctx:
    field: str
    max_points: int
    min_points: int
    decompress_limit: int
    fmt: str = "cloud"
    want_colors: bool = False
    colors: np.ndarray | None = None  # (n, 3) float64 RGB in [0, 1], rows as the parsed points (PLY only)

    def bad(self, msg: str) -> BadInput:
        return BadInput(f"{self.field}: {msg}", field=self.field)

    def unsupported(self, msg: str) -> UnsupportedFormat:
        return UnsupportedFormat(f"{self.field}: {msg}", field=self.field)

    def too_large(self, msg: str) -> TooLarge:
        return TooLarge(f"{self.field}: {msg}", field=self.field)

    def too_few(self, msg: str) -> TooFewPoints:
        return TooFewPoints(f"{self.field}: {msg}", field=self.field)

    def check_declared(self, n: int, what: str) -> None:
        """Reject a declared point count above ``max_points`` before any body is read."""
        if n > self.max_points:
            raise self.too_large(f"{what} declares {n} points; the limit is {self.max_points}")


def _make_ctx(field: object, max_points: object, min_points: object, limit: object = None) -> _Ctx:
    name = field if isinstance(field, str) and field else "cloud"
    for label, v in (("max_points", max_points), ("min_points", min_points)):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 0:
            raise BadInput(f"{name}: {label} must be a non-negative integer, got {v!r}", field=name)
    if limit is None:
        limit = default_decompress_limit(int(max_points))  # type: ignore[arg-type]
    elif isinstance(limit, bool) or not isinstance(limit, numbers.Integral) or limit <= 0:
        raise BadInput(f"{name}: max_decompressed_bytes must be a positive integer, got {limit!r}", field=name)
    return _Ctx(name, int(max_points), int(min_points), int(limit))  # type: ignore[arg-type]


def _short(b: bytes | str, n: int = 40) -> str:
    """A short printable excerpt for error messages."""
    s = b.decode("latin-1") if isinstance(b, (bytes, bytearray)) else b
    s = s if len(s) <= n else s[:n] + "..."
    return repr(s)


# ------------------------------------------------------------------------------------------------------------
# public API
# ------------------------------------------------------------------------------------------------------------


def parse_cloud(
    data: bytes,
    filename: str | None = None,
    *,
    max_points: int = DEFAULT_MAX_POINTS,
    min_points: int = 3,
    field: str = "cloud",
    max_decompressed_bytes: int | None = None,
) -> np.ndarray:
    """Bytes of an uploaded point cloud -> (N, 3) float64 xyz (meters, as given).

    Raises BadInput / UnsupportedFormat / TooLarge / TooFewPoints, and nothing else.
    ``max_decompressed_bytes`` caps the output of a gzip wrapper (default: ``default_decompress_limit``).
    """
    return _parse_guarded(data, filename, _make_ctx(field, max_points, min_points, max_decompressed_bytes))


def parse_cloud_colors(
    data: bytes,
    filename: str | None = None,
    *,
    max_points: int = DEFAULT_MAX_POINTS,
    min_points: int = 3,
    field: str = "cloud",
    max_decompressed_bytes: int | None = None,
    colors: bool = True,
) -> tuple[np.ndarray, np.ndarray | None]:
    """As ``parse_cloud``, plus the points' colours: -> (xyz (N, 3), RGB (N, 3) float64 in [0, 1] or None).

    Colours are read from PLY vertex properties red / green / blue (also r / g / b, diffuse_red ...):
    integer types scaled by their maximum (uchar: 255, ushort: 65535), float types taken as given when
    within [0, 1], else as 0-255. Other formats, a PLY without them, or ``colors=False`` give None.
    """
    ctx = _make_ctx(field, max_points, min_points, max_decompressed_bytes)
    ctx.want_colors = bool(colors)
    return _parse_guarded(data, filename, ctx), ctx.colors


def _parse_guarded(data: object, filename: str | None, ctx: _Ctx) -> np.ndarray:
    """``_parse_cloud`` under the parser contract: DiffRegError 4xx or the points, nothing else escapes."""
    try:
        # casts of signalling NaNs / out-of-range values would warn; they are caught as non-finite instead
        with np.errstate(invalid="ignore", over="ignore"):
            return _parse_cloud(data, filename, ctx)
    except DiffRegError:
        raise
    except MemoryError:
        raise ctx.too_large(f"not enough memory to parse this {ctx.fmt} upload") from None
    except Exception as exc:  # the contract: no other exception escapes
        if not _SAFETY_NET:
            raise
        log.exception("unexpected error while parsing %s upload %r", ctx.fmt, filename)
        raise ctx.bad(f"could not parse the {ctx.fmt} upload ({type(exc).__name__}: {exc})") from exc


def parse_points_json(
    value: object,
    *,
    max_points: int = DEFAULT_MAX_POINTS,
    min_points: int = 3,
    field: str = "cloud",
) -> np.ndarray:
    """A JSON value (a list of ``[x, y, z]`` lists of numbers) -> (N, 3) float64, with the same checks."""
    ctx = _make_ctx(field, max_points, min_points)
    ctx.fmt = "JSON"
    try:
        return _parse_points_json(value, ctx)
    except DiffRegError:
        raise
    except MemoryError:
        raise ctx.too_large("not enough memory to parse the JSON points") from None
    except Exception as exc:
        if not _SAFETY_NET:
            raise
        log.exception("unexpected error while parsing JSON points")
        raise ctx.bad(f"could not parse the JSON points ({type(exc).__name__}: {exc})") from exc


def sniff_format(data: bytes, filename: str | None, *, field: str = "cloud") -> str:
    """Which of ``SUPPORTED_FORMATS`` ``data`` is: magic bytes first, then the extension of ``filename``,
    then (no or unknown extension) a look at the text.  For gzip data the format of the decompressed
    content is returned (only its first 64 KiB are inflated).  Raises BadInput / UnsupportedFormat."""
    ctx = _make_ctx(field, DEFAULT_MAX_POINTS, 0)
    try:
        buf = _as_buffer(data, ctx)
        if buf[:2] == _GZIP_MAGIC:
            inner = _gunzip(buf, ctx, peek=_SNIFF_BYTES)
            if inner[:2] == _GZIP_MAGIC:
                raise ctx.unsupported("nested gzip (gzip inside gzip) is not supported")
            return _sniff(inner, _strip_gz(filename), ctx)
        return _sniff(buf, filename, ctx)
    except DiffRegError:
        raise
    except Exception as exc:
        if not _SAFETY_NET:
            raise
        log.exception("unexpected error while sniffing %r", filename)
        raise ctx.bad(f"could not detect the point cloud format ({type(exc).__name__}: {exc})") from exc


# ------------------------------------------------------------------------------------------------------------
# dispatch, sniffing, gzip
# ------------------------------------------------------------------------------------------------------------


def _as_buffer(data: object, ctx: _Ctx) -> bytes | bytearray:
    if isinstance(data, memoryview):
        data = data.tobytes()
    if not isinstance(data, (bytes, bytearray)):
        raise ctx.bad(f"expected the upload as bytes, got {type(data).__name__}")
    if not data:
        raise ctx.bad("the upload is empty (0 bytes)")
    return data


def _parse_cloud(data: object, filename: str | None, ctx: _Ctx) -> np.ndarray:
    buf = _as_buffer(data, ctx)
    if buf[:2] == _GZIP_MAGIC:
        ctx.fmt = "gzip"
        buf = _gunzip(buf, ctx)
        if not buf:
            raise ctx.bad("the gzip stream decompresses to 0 bytes")
        if buf[:2] == _GZIP_MAGIC:
            raise ctx.unsupported("nested gzip (gzip inside gzip) is not supported")
        filename = _strip_gz(filename)
    fmt = _sniff(buf, filename, ctx)
    ctx.fmt = fmt.upper()
    if fmt == "ply":
        return _parse_ply(buf, ctx)
    if fmt == "pcd":
        return _parse_pcd(buf, ctx)
    if fmt == "npy":
        return _parse_npy(buf, ctx)
    if fmt == "npz":
        return _parse_npz(buf, ctx)
    if fmt in ("las", "laz"):
        return _parse_las(buf, ctx)
    return _parse_text(buf, fmt, ctx)


def _strip_gz(filename: str | None) -> str | None:
    if isinstance(filename, str) and filename.lower().endswith(".gz"):
        return filename[:-3]
    return filename


def _extension(filename: str | None) -> str:
    if not filename or not isinstance(filename, str):
        return ""
    base = re.split(r"[\\/]", filename)[-1]
    if base.lower().endswith(".gz"):
        base = base[:-3]
    if "." not in base.strip("."):
        return ""
    return base.rsplit(".", 1)[-1].lower()


_PCD_MAGIC_RE = re.compile(rb"\A(?:\xef\xbb\xbf)?\s*(?:#[^\n]*\n\s*)*(?:VERSION|FIELDS)\b")


def _sniff(buf: bytes | bytearray, filename: str | None, ctx: _Ctx) -> str:
    head = bytes(buf[:_SNIFF_BYTES])
    if head.startswith(b"ply") and head[3:4] in (b"\n", b"\r", b" ", b"\t"):
        return "ply"
    if head.startswith(_NPY_MAGIC):
        return "npy"
    if head.startswith(_ZIP_MAGICS):
        return "npz"
    if head.startswith(_LAS_MAGIC):
        return "laz" if len(head) > _LAS_PF_ID and _las_compressed(head[_LAS_PF_ID]) else "las"
    if _PCD_MAGIC_RE.match(head):
        return "pcd"
    ext = _extension(filename)
    if ext in SUPPORTED_FORMATS:
        return ext
    text_kind = _sniff_text(head)
    if text_kind:
        return text_kind
    supported = ", ".join(SUPPORTED_FORMATS)
    if ext:
        raise ctx.unsupported(
            f"file extension '.{ext}' is not a supported point cloud format (supported: {supported}, "
            "optionally gzip-compressed) and the content is not recognizable"
        )
    raise ctx.unsupported(
        "could not detect the point cloud format: no PLY/PCD/NPY/NPZ/LAS signature, no recognizable file "
        f"extension, and the content is not numeric text (supported: {supported})"
    )


def _sniff_text(head: bytes) -> str | None:
    """'xyz' / 'csv' if ``head`` looks like numeric text (a row of >= 3 numbers among its first lines)."""
    if b"\x00" in head:
        return None
    text = head.decode("utf-8", errors="replace").lstrip("\ufeff")
    lines = text.splitlines()
    if len(head) == _SNIFF_BYTES and lines:
        lines = lines[:-1]  # the last line may be cut
    seen = 0
    for line in lines:
        s = line.strip()
        if not s or s.startswith(("#", "//")):
            continue
        seen += 1
        if seen > 50:
            break
        delim = _pick_delimiter(s)
        toks = s.split(delim) if delim else s.split()
        if len(toks) >= 3 and all(_is_number(t) for t in toks):
            return "csv" if delim == "," else "xyz"
    return None


def _gunzip(buf: bytes | bytearray, ctx: _Ctx, *, peek: int | None = None) -> bytearray:
    """Stream-inflate a gzip body (all members), raising TooLarge past ``ctx.decompress_limit`` bytes.
    With ``peek``, stop quietly after that many output bytes (for sniffing)."""
    limit = ctx.decompress_limit
    out = bytearray()
    inp: bytes | bytearray = buf
    dec = zlib.decompressobj(wbits=16 + zlib.MAX_WBITS)
    members = 1
    try:
        while True:
            want = _CHUNK if peek is None else max(1, min(_CHUNK, peek - len(out)))
            piece = dec.decompress(inp, want)
            out += piece
            if peek is not None and len(out) >= peek:
                return out
            if len(out) > limit:
                raise ctx.too_large(
                    f"the gzip stream decompresses to more than {limit} bytes (the decompression limit); "
                    "upload fewer points or raise the limit"
                )
            if dec.eof:
                rest = dec.unused_data
                if rest[:2] == _GZIP_MAGIC:  # concatenated gzip members
                    members += 1
                    dec = zlib.decompressobj(wbits=16 + zlib.MAX_WBITS)
                    inp = rest
                    continue
                return out  # trailing padding / garbage after the last member is ignored, like gzip(1)
            tail = dec.unconsumed_tail
            if not piece and len(tail) >= len(inp):
                if peek is not None:
                    return out  # a truncated stream still gives something to sniff
                raise ctx.bad(
                    f"the gzip stream is truncated: member {members} ends after {len(out)} decompressed bytes "
                    "without its end marker"
                )
            inp = tail
    except zlib.error as exc:
        raise ctx.bad(f"corrupt gzip data (member {members}, after {len(out)} decompressed bytes): {exc}") from None


# ------------------------------------------------------------------------------------------------------------
# shared post-processing
# ------------------------------------------------------------------------------------------------------------


def _finalize(
    xyz: np.ndarray,
    ctx: _Ctx,
    *,
    where: Callable[[int], str] = lambda k: f"point {k} (0-based)",
    drop_nonfinite: bool = False,
) -> np.ndarray:
    n = int(xyz.shape[0])
    if n > ctx.max_points:
        raise ctx.too_large(f"the {ctx.fmt} data holds {n} points; the limit is {ctx.max_points}")
    out = np.array(xyz, dtype=np.float64, order="C", copy=True)
    if out.ndim != 2 or out.shape[1] != 3:  # internal invariant, never user input
        raise ctx.bad(f"internal: parsed coordinates have shape {out.shape}")
    finite = np.isfinite(out).all(axis=1)
    dropped = 0
    if not finite.all():
        if drop_nonfinite:
            dropped = int(n - np.count_nonzero(finite))
            out = np.ascontiguousarray(out[finite])
            if ctx.colors is not None:
                ctx.colors = np.ascontiguousarray(ctx.colors[finite])
        else:
            k = int(np.argmin(finite))
            raise ctx.bad(
                f"{where(k)} has a non-finite coordinate ({float(out[k, 0])!r}, {float(out[k, 1])!r}, "
                f"{float(out[k, 2])!r}); "
                "NaN and infinity are not allowed"
            )
    if out.shape[0] < ctx.min_points:
        extra = f" after dropping {dropped} points with NaN/inf coordinates" if dropped else ""
        raise ctx.too_few(
            f"the {ctx.fmt} data holds {out.shape[0]} valid points{extra}; at least {ctx.min_points} are needed"
        )
    return out


# ------------------------------------------------------------------------------------------------------------
# text rows (shared by XYZ/TXT/CSV/PTS, ASCII PLY and ASCII PCD)
# ------------------------------------------------------------------------------------------------------------


def _decode_text(buf: bytes | bytearray, ctx: _Ctx, what: str, base_offset: int = 0) -> str:
    try:
        text = buf.decode("utf-8")
    except UnicodeDecodeError as exc:
        pos = base_offset + exc.start
        raise ctx.bad(
            f"the {what} is not valid UTF-8/ASCII text: byte 0x{buf[exc.start]:02x} at offset {pos} "
            "(is this a binary file with the wrong extension?)"
        ) from None
    if text.startswith("\ufeff"):
        text = text[1:]
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    if "\x00" in text:
        raise ctx.bad(f"the {what} contains NUL bytes at offset {base_offset + text.index(chr(0))} (binary data?)")
    return text


def _is_number(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def _pick_delimiter(line: str) -> str | None:
    if "," in line:
        return ","
    if ";" in line:
        return ";"
    return None


def _parse_rows(
    rows: list[str],
    ncols: int,
    delimiter: str | None,
    lineno: Callable[[int], int],
    ctx: _Ctx,
) -> np.ndarray:
    """Parse ``rows`` (non-blank text lines) into an (len(rows), ncols) float64 array.  Fast path
    ``np.loadtxt``; on any failure a Python scan names the first bad line (``lineno(k)`` is the 1-based file
    line of row k)."""
    if not rows:
        return np.empty((0, ncols), dtype=np.float64)
    try:
        arr = np.loadtxt(rows, dtype=np.float64, delimiter=delimiter, comments=None, ndmin=2, quotechar=None)
        if arr.shape == (len(rows), ncols):
            return arr
        err: str = f"got shape {arr.shape}"
    except (ValueError, TypeError, IndexError) as exc:
        err = str(exc)
    for k, row in enumerate(rows):
        toks = row.split(delimiter) if delimiter else row.split()
        if len(toks) != ncols:
            raise ctx.bad(
                f"{ctx.fmt} line {lineno(k)} has {len(toks)} values but {ncols} were expected "
                f"(ragged row: {_short(row.strip())})"
            )
        for j, tok in enumerate(toks):
            if not _is_number(tok):
                raise ctx.bad(f"{ctx.fmt} line {lineno(k)}, column {j + 1}: {_short(tok.strip())} is not a number")
    raise ctx.bad(f"could not parse the {ctx.fmt} numeric rows: {err}")


def _take_rows(lines: list[str], start: int, n: int) -> tuple[list[str], Callable[[int], int], int]:
    """The next ``n`` non-blank lines from ``lines[start:]``: (rows, k -> index in ``lines``, next index)."""
    chunk = lines[start : start + n]
    if len(chunk) == n and all(chunk):
        return chunk, (lambda k: start + k), start + n
    rows: list[str] = []
    idx: list[int] = []
    i = start
    end = len(lines)
    while i < end and len(rows) < n:
        if lines[i].strip():
            rows.append(lines[i])
            idx.append(i)
        i += 1
    return rows, idx.__getitem__, i


# ------------------------------------------------------------------------------------------------------------
# XYZ / TXT / CSV / PTS
# ------------------------------------------------------------------------------------------------------------


def _is_comment(s: str) -> bool:
    return s.startswith(("#", "//"))


def _parse_text(buf: bytes | bytearray, fmt: str, ctx: _Ctx) -> np.ndarray:
    text = _decode_text(buf, ctx, f"{fmt.upper()} file")
    lines = text.split("\n")
    # leading part: blank lines, comments, non-numeric header lines, an optional point-count line (PTS)
    first = -1
    count_line: tuple[int, int] | None = None  # (line index, declared count)
    for i, line in enumerate(lines):
        s = line.strip()
        if not s or _is_comment(s):
            continue
        delim = _pick_delimiter(s)
        toks = s.split(delim) if delim else s.split()
        if not _is_number(toks[0].strip()):
            if count_line is not None:
                raise ctx.bad(f"{ctx.fmt} line {i + 1}: {_short(s)} is not numeric (after the point-count line)")
            continue  # a header line such as "x y z" or "X,Y,Z,R,G,B"
        if count_line is None and len(toks) == 1 and re.fullmatch(r"[0-9]{1,18}", toks[0].strip()):
            count_line = (i, int(toks[0]))
            ctx.check_declared(count_line[1], f"the {ctx.fmt} point-count line {i + 1}")
            continue
        first = i
        break
    if first < 0:
        if count_line is not None and count_line[1] == 0:
            return _finalize(np.empty((0, 3)), ctx)
        raise ctx.bad(f"the {ctx.fmt} file holds no numeric rows (expected lines of at least 3 numbers: x y z)")

    s0 = lines[first].strip()
    delim = _pick_delimiter(s0)
    ncols = len(s0.split(delim) if delim else s0.split())
    if ncols < 3:
        raise ctx.bad(f"{ctx.fmt} line {first + 1} has {ncols} value(s); at least 3 (x y z) are needed")

    tail = lines[first:]
    rows = [ln for ln in tail if (s := ln.strip()) and not _is_comment(s)]
    if len(rows) == len(tail):
        lineno: Callable[[int], int] = lambda k: first + k + 1
    else:
        keep = [first + j for j, ln in enumerate(tail) if (s := ln.strip()) and not _is_comment(s)]
        lineno = lambda k: keep[k] + 1
    if len(rows) > ctx.max_points:
        raise ctx.too_large(f"the {ctx.fmt} file holds {len(rows)} data rows; the limit is {ctx.max_points} points")
    if count_line is not None and count_line[1] != len(rows):
        raise ctx.bad(
            f"the {ctx.fmt} point-count line {count_line[0] + 1} declares {count_line[1]} points "
            f"but the file holds {len(rows)} data rows"
        )
    arr = _parse_rows(rows, ncols, delim, lineno, ctx)
    return _finalize(arr[:, :3], ctx, where=lambda k: f"{ctx.fmt} line {lineno(k)}")


# ------------------------------------------------------------------------------------------------------------
# PLY
# ------------------------------------------------------------------------------------------------------------

_PLY_TYPES: dict[str, str] = {
    "char": "i1", "int8": "i1",
    "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4",
    "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8",
}  # fmt: skip
_PLY_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
_END_HEADER_RE = re.compile(rb"(?:\A|\n)end_header[ \t]*(?:\r?\n|\r|\Z)")


@dataclass
class _PlyProp:
    name: str
    code: str  # numpy code without byte order, e.g. "f4"
    count_code: str | None = None  # set for list properties


@dataclass
class _PlyElement:
    name: str
    count: int
    line: int
    props: list[_PlyProp]

    @property
    def has_list(self) -> bool:
        return any(p.count_code is not None for p in self.props)


def _ply_header(buf: bytes | bytearray, ctx: _Ctx) -> tuple[str, list[_PlyElement], int, int]:
    """-> (format, elements, body offset, number of header lines)."""
    head = bytes(buf[:_HEADER_MAX])
    m = _END_HEADER_RE.search(head)
    if m is None:
        within = f" within the first {_HEADER_MAX} bytes" if len(buf) > _HEADER_MAX else ""
        raise ctx.bad(f"PLY header has no 'end_header' line{within} (truncated or not a PLY file)")
    body_start = m.end()
    lines = head[: m.start()].decode("latin-1").replace("\r\n", "\n").replace("\r", "\n").split("\n")
    nlines = len(lines) + 1
    if lines[0].strip() != "ply":
        raise ctx.bad(f"PLY line 1 is {_short(lines[0])}; a PLY file must start with the line 'ply'")
    fmt: str | None = None
    elements: list[_PlyElement] = []
    for i, raw in enumerate(lines[1:], start=2):
        toks = raw.split()
        if not toks or toks[0] in ("comment", "obj_info"):
            continue
        kw = toks[0]
        if kw == "format":
            if len(toks) < 2 or toks[1] not in _PLY_FORMATS:
                raise ctx.bad(
                    f"PLY header line {i}: unknown format {_short(raw.strip())}; expected 'format ascii 1.0', "
                    "'format binary_little_endian 1.0' or 'format binary_big_endian 1.0'"
                )
            if fmt is not None:
                raise ctx.bad(f"PLY header line {i}: a second 'format' line")
            fmt = toks[1]
        elif kw == "element":
            if len(toks) != 3:
                raise ctx.bad(f"PLY header line {i}: expected 'element <name> <count>', got {_short(raw.strip())}")
            try:
                count = int(toks[2])
            except ValueError:
                raise ctx.bad(
                    f"PLY header line {i}: the {toks[1]} count {_short(toks[2])} is not an integer"
                ) from None
            if count < 0:
                raise ctx.bad(f"PLY header line {i}: the {toks[1]} count {count} is negative")
            elements.append(_PlyElement(toks[1], count, i, []))
        elif kw == "property":
            if not elements:
                raise ctx.bad(f"PLY header line {i}: 'property' before any 'element' line")
            el = elements[-1]
            if len(toks) >= 2 and toks[1] == "list":
                if len(toks) != 5:
                    raise ctx.bad(
                        f"PLY header line {i}: expected 'property list <count type> <item type> <name>', "
                        f"got {_short(raw.strip())}"
                    )
                ctype, itype, name = toks[2], toks[3], toks[4]
                if ctype not in _PLY_TYPES or itype not in _PLY_TYPES:
                    bad_t = ctype if ctype not in _PLY_TYPES else itype
                    raise ctx.bad(f"PLY header line {i}: unknown property type {_short(bad_t)}")
                if _PLY_TYPES[ctype][0] == "f":
                    raise ctx.bad(f"PLY header line {i}: list count type '{ctype}' must be an integer type")
                prop = _PlyProp(name, _PLY_TYPES[itype], _PLY_TYPES[ctype])
            else:
                if len(toks) != 3:
                    raise ctx.bad(f"PLY header line {i}: expected 'property <type> <name>', got {_short(raw.strip())}")
                if toks[1] not in _PLY_TYPES:
                    raise ctx.bad(
                        f"PLY header line {i}: unknown property type {_short(toks[1])} "
                        f"(known: {', '.join(sorted(_PLY_TYPES))})"
                    )
                prop = _PlyProp(toks[2], _PLY_TYPES[toks[1]])
            if any(p.name == prop.name for p in el.props):
                raise ctx.bad(f"PLY header line {i}: duplicate property '{prop.name}' in element '{el.name}'")
            el.props.append(prop)
        else:
            raise ctx.bad(f"PLY header line {i}: unknown keyword {_short(kw)}")
    if fmt is None:
        raise ctx.bad("PLY header has no 'format' line")
    return fmt, elements, body_start, nlines


def _ply_xyz_index(vertex: _PlyElement, ctx: _Ctx) -> list[int]:
    names = [p.name for p in vertex.props]
    out = []
    for axis in ("x", "y", "z"):
        if axis in names:
            out.append(names.index(axis))
            continue
        lowered = [n.lower() for n in names]
        if axis in lowered:
            out.append(lowered.index(axis))
            continue
        raise ctx.bad(
            f"PLY vertex element has no '{axis}' property (properties: {', '.join(names) or 'none'})"
        )
    for j in out:
        if vertex.props[j].count_code is not None:
            raise ctx.bad(f"PLY vertex property '{names[j]}' is a list; x, y and z must be scalars")
    return out


_PLY_COLOR_NAMES = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"))


def _ply_color_index(vertex: _PlyElement) -> list[int] | None:
    """Indices of the vertex element's colour properties (scalar red, green, blue or an alias) or None."""
    lowered = [p.name.lower() for p in vertex.props]
    for names in _PLY_COLOR_NAMES:
        if all(n in lowered for n in names):
            idx = [lowered.index(n) for n in names]
            if all(vertex.props[j].count_code is None for j in idx):
                return idx
    return None


def _read_ply_colors(vertex: _PlyElement, column: Callable[[int], np.ndarray], ctx: _Ctx) -> None:
    """When colours are wanted and the vertex element has them: ``ctx.colors`` = the columns ``column(j)`` of
    the colour properties as float64 RGB in [0, 1] (the first property's type decides the scale)."""
    icol = _ply_color_index(vertex) if ctx.want_colors else None
    if icol is not None:
        cols = np.stack([column(j) for j in icol], axis=1)
        ctx.colors = _unit_colors(cols, vertex.props[icol[0]].code, ctx)


def _unit_colors(rgb: np.ndarray, code: str, ctx: _Ctx) -> np.ndarray:
    """Raw colour columns (n, 3) of numpy type ``code`` -> float64 in [0, 1]; non-finite values are a 4xx."""
    c = np.asarray(rgb, dtype=np.float64)
    if code[0] in "iu":
        c = c / float(np.iinfo(np.dtype(code)).max)
    else:
        if not np.isfinite(c).all():
            raise ctx.bad("PLY vertex colours hold NaN or infinity")
        if c.size and c.max() > 1.0:
            c = c / 255.0
    return np.clip(c, 0.0, 1.0)


def _parse_ply(buf: bytes | bytearray, ctx: _Ctx) -> np.ndarray:
    fmt, elements, body_start, nlines = _ply_header(buf, ctx)
    vi = next((k for k, el in enumerate(elements) if el.name == "vertex"), None)
    if vi is None:
        names = ", ".join(el.name for el in elements) or "none"
        raise ctx.bad(f"PLY header declares no 'vertex' element (elements: {names})")
    vertex = elements[vi]
    ixyz = _ply_xyz_index(vertex, ctx)
    lists = [p.name for p in vertex.props if p.count_code is not None]
    if lists:
        raise ctx.bad(
            f"PLY vertex element has list property '{lists[0]}'; list properties inside the vertex "
            "element are not supported"
        )
    ctx.check_declared(vertex.count, f"the PLY header (element vertex, line {vertex.line})")
    if fmt == "ascii":
        return _ply_ascii(buf, elements, vi, ixyz, body_start, nlines, ctx)
    endian = _PLY_FORMATS[fmt]
    offset = body_start
    for el in elements[:vi]:
        offset = _ply_skip_binary(buf, offset, el, endian, ctx)
    dtype = np.dtype([(p.name, endian + p.code) for p in vertex.props])
    n = vertex.count
    need = n * dtype.itemsize
    avail = len(buf) - offset
    if avail < need:
        whole = avail // dtype.itemsize if dtype.itemsize else 0
        raise ctx.bad(
            f"PLY header declares {n} vertices ({dtype.itemsize} bytes each, {need} bytes) but the binary "
            f"body holds only {max(avail, 0)} bytes from offset {offset}, i.e. {whole} complete vertices "
            "(truncated upload?)"
        )
    arr = np.frombuffer(buf, dtype=dtype, count=n, offset=offset)
    xyz = np.empty((n, 3), dtype=np.float64)
    for c, j in enumerate(ixyz):
        xyz[:, c] = arr[vertex.props[j].name]
    _read_ply_colors(vertex, lambda j: arr[vertex.props[j].name], ctx)
    return _finalize(xyz, ctx, where=lambda k: f"PLY vertex {k} (0-based)")


def _ply_skip_binary(buf: bytes | bytearray, offset: int, el: _PlyElement, endian: str, ctx: _Ctx) -> int:
    """Offset just past the binary records of ``el`` (an element before the vertex element)."""
    total = len(buf)
    if not el.has_list:
        size = np.dtype([(p.name, endian + p.code) for p in el.props]).itemsize if el.props else 0
        end = offset + el.count * size
        if end > total:
            raise ctx.bad(
                f"PLY element '{el.name}' (before the vertices) needs {el.count * size} bytes from offset "
                f"{offset} but the file ends at {total} (truncated?)"
            )
        return end
    if el.count == 0:
        return offset

    def truncated(rec: int) -> BadInput:
        return ctx.bad(
            f"PLY element '{el.name}' (before the vertices) is truncated: record {rec} of {el.count} "
            f"runs past the end of the file ({total} bytes)"
        )

    fmts = [(struct.Struct(endian + _struct_code(p.count_code)), np.dtype(p.code).itemsize) if p.count_code
            else (None, np.dtype(p.code).itemsize) for p in el.props]  # fmt: skip

    def one(pos: int, rec: int) -> tuple[int, list[int]]:
        counts = []
        for (cst, isize) in fmts:
            if cst is None:
                pos += isize
                continue
            if pos + cst.size > total:
                raise truncated(rec)
            (cnt,) = cst.unpack_from(buf, pos)
            if cnt < 0:
                raise ctx.bad(f"PLY element '{el.name}' record {rec}: negative list length {cnt}")
            counts.append(cnt)
            pos += cst.size + cnt * isize
        if pos > total:
            raise truncated(rec)
        return pos, counts

    # fast path: every record has the same list lengths as the first one (e.g. all triangles)
    end0, counts0 = one(offset, 0)
    stride = end0 - offset
    if stride > 0 and offset + el.count * stride <= total:
        fields = []
        ci = 0
        for j, p in enumerate(el.props):
            if p.count_code is None:
                fields.append((f"f{j}", endian + p.code))
            else:
                fields.append((f"n{j}", endian + p.count_code))
                if counts0[ci]:
                    fields.append((f"f{j}", endian + p.code, (counts0[ci],)))
                ci += 1
        rec_dtype = np.dtype(fields)
        if rec_dtype.itemsize == stride:
            recs = np.frombuffer(buf, dtype=rec_dtype, count=el.count, offset=offset)
            ci = 0
            uniform = True
            for j, p in enumerate(el.props):
                if p.count_code is not None:
                    if not np.all(recs[f"n{j}"] == counts0[ci]):
                        uniform = False
                        break
                    ci += 1
            if uniform:
                return offset + el.count * stride
    pos = end0
    for rec in range(1, el.count):
        pos, _ = one(pos, rec)
    return pos


def _struct_code(code: str) -> str:
    return {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "i8": "q", "u8": "Q"}[code]


def _ply_ascii(
    buf: bytes | bytearray,
    elements: list[_PlyElement],
    vi: int,
    ixyz: list[int],
    body_start: int,
    nlines: int,
    ctx: _Ctx,
) -> np.ndarray:
    text = _decode_text(buf[body_start:], ctx, "ASCII PLY body", base_offset=body_start)
    lines = text.split("\n")
    pos = 0
    for el in elements[:vi]:
        got, _, pos = _take_rows(lines, pos, el.count)
        if len(got) < el.count:
            raise ctx.bad(
                f"PLY header declares {el.count} '{el.name}' elements before the vertices but the ASCII "
                f"body holds only {len(got)} lines for them"
            )
    vertex = elements[vi]
    rows, index, _ = _take_rows(lines, pos, vertex.count)
    if len(rows) < vertex.count:
        raise ctx.bad(
            f"PLY header declares {vertex.count} vertices but the ASCII body holds only {len(rows)} vertex lines "
            "(truncated upload?)"
        )

    def lineno(k: int) -> int:
        return nlines + index(k) + 1

    arr = _parse_rows(rows, len(vertex.props), None, lineno, ctx)
    _read_ply_colors(vertex, lambda j: arr[:, j], ctx)
    return _finalize(arr[:, ixyz], ctx, where=lambda k: f"PLY line {lineno(k)} (vertex {k})")


# ------------------------------------------------------------------------------------------------------------
# PCD
# ------------------------------------------------------------------------------------------------------------

_PCD_MAX_COUNT = 1 << 16  # feature descriptors reach a few hundred (VFH: 308, SHOT: 352)
_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")


def _pcd_int(vals: list[str], key: str, line: int, ctx: _Ctx) -> int:
    if len(vals) != 1:
        raise ctx.bad(f"PCD header line {line}: {key} needs one integer, got {_short(' '.join(vals))}")
    try:
        v = int(vals[0])
    except ValueError:
        raise ctx.bad(f"PCD header line {line}: {key} {_short(vals[0])} is not an integer") from None
    if v < 0:
        raise ctx.bad(f"PCD header line {line}: {key} {v} is negative")
    return v


def _parse_pcd(buf: bytes | bytearray, ctx: _Ctx) -> np.ndarray:
    hdr: dict[str, tuple[list[str], int]] = {}
    pos = 0
    line_no = 0
    total = len(buf)
    if buf[:3] == b"\xef\xbb\xbf":
        pos = 3
    data_mode: str | None = None
    while pos < total:
        nl = buf.find(b"\n", pos, pos + _HEADER_MAX)
        end = nl if nl >= 0 else total
        if end - pos >= _HEADER_MAX or pos >= _HEADER_MAX:
            raise ctx.bad(f"PCD header is longer than {_HEADER_MAX} bytes (no DATA line?)")
        raw = bytes(buf[pos:end]).decode("latin-1").strip()
        line_no += 1
        pos = end + 1 if nl >= 0 else total
        if not raw or raw.startswith("#"):
            continue
        key, *vals = raw.split()
        key = key.upper()
        if key not in _PCD_KEYS:
            if not raw.isprintable():
                raise ctx.bad(
                    f"PCD header has no DATA line: line {line_no} is binary data, not a header keyword"
                )
            raise ctx.bad(f"PCD header line {line_no}: unknown keyword {_short(key)}")
        if key in hdr:
            raise ctx.bad(f"PCD header line {line_no}: duplicate {key} line")
        hdr[key] = (vals, line_no)
        if key == "DATA":
            data_mode = vals[0].lower() if len(vals) == 1 else " ".join(vals)
            break
    if data_mode is None:
        raise ctx.bad("PCD header has no DATA line (truncated or not a PCD file)")
    if data_mode not in ("ascii", "binary", "binary_compressed"):
        raise ctx.bad(
            f"PCD header line {hdr['DATA'][1]}: DATA {_short(data_mode)} is not one of ascii, binary, "
            "binary_compressed"
        )
    if "FIELDS" not in hdr:
        raise ctx.bad("PCD header has no FIELDS line")
    fields, fline = hdr["FIELDS"]
    nf = len(fields)
    if nf == 0:
        raise ctx.bad(f"PCD header line {fline}: FIELDS is empty")

    def per_field(key: str, default: list[str] | None) -> tuple[list[str], int]:
        if key not in hdr:
            if default is None:
                raise ctx.bad(f"PCD header has no {key} line")
            return default, 0
        vals, ln = hdr[key]
        if len(vals) != nf:
            raise ctx.bad(f"PCD header line {ln}: {key} has {len(vals)} entries but FIELDS has {nf}")
        return vals, ln

    sizes_s, sline = per_field("SIZE", None)
    types_s, tline = per_field("TYPE", None)
    counts_s, cline = per_field("COUNT", ["1"] * nf)
    codes: list[str] = []
    counts: list[int] = []
    for j in range(nf):
        try:
            size = int(sizes_s[j])
            count = int(counts_s[j])
        except ValueError:
            raise ctx.bad(
                f"PCD header: SIZE/COUNT of field '{fields[j]}' ({_short(sizes_s[j])}/{_short(counts_s[j])}) "
                "is not an integer"
            ) from None
        t = types_s[j].upper()
        if t not in ("I", "U", "F") or size not in (1, 2, 4, 8) or (t == "F" and size == 1):
            raise ctx.bad(
                f"PCD header line {tline}: field '{fields[j]}' has unsupported TYPE {_short(types_s[j])} "
                f"with SIZE {size} (expected I/U with 1/2/4/8 bytes or F with 2/4/8)"
            )
        if not 1 <= count <= _PCD_MAX_COUNT:
            raise ctx.bad(
                f"PCD header line {cline}: field '{fields[j]}' has COUNT {count}; must be 1..{_PCD_MAX_COUNT}"
            )
        codes.append({"I": "<i", "U": "<u", "F": "<f"}[t] + str(size))
        counts.append(count)
    try:
        ixyz = [fields.index(a) for a in ("x", "y", "z")]
    except ValueError:
        raise ctx.bad(f"PCD FIELDS has no x, y and z (fields: {' '.join(fields)})") from None

    npts: int | None = None
    if "POINTS" in hdr:
        npts = _pcd_int(hdr["POINTS"][0], "POINTS", hdr["POINTS"][1], ctx)
    if "WIDTH" in hdr and "HEIGHT" in hdr:
        w = _pcd_int(hdr["WIDTH"][0], "WIDTH", hdr["WIDTH"][1], ctx)
        h = _pcd_int(hdr["HEIGHT"][0], "HEIGHT", hdr["HEIGHT"][1], ctx)
        if npts is None:
            npts = w * h
        elif w * h != npts:
            raise ctx.bad(f"PCD header: WIDTH {w} x HEIGHT {h} = {w * h} disagrees with POINTS {npts}")
    elif npts is None and "WIDTH" in hdr:
        npts = _pcd_int(hdr["WIDTH"][0], "WIDTH", hdr["WIDTH"][1], ctx)
    if npts is None:
        raise ctx.bad("PCD header has neither POINTS nor WIDTH/HEIGHT: the point count is unknown")
    ctx.check_declared(npts, "the PCD header (POINTS)")

    names = [f if f not in fields[:j] and f != "_" else f"_pad{j}" for j, f in enumerate(fields)]
    if data_mode == "ascii":
        xyz = _pcd_ascii(buf, pos, npts, counts, ixyz, line_no, ctx)
    elif data_mode == "binary":
        dtype = np.dtype([(nm, c, (k,)) if k > 1 else (nm, c) for nm, c, k in zip(names, codes, counts)])
        need = npts * dtype.itemsize
        avail = total - pos
        if avail < need:
            raise ctx.bad(
                f"PCD header declares {npts} points ({dtype.itemsize} bytes each, {need} bytes) but the binary "
                f"body holds only {avail} bytes, i.e. {avail // dtype.itemsize} complete points (truncated upload?)"
            )
        arr = np.frombuffer(buf, dtype=dtype, count=npts, offset=pos)
        xyz = np.empty((npts, 3), dtype=np.float64)
        for c, j in enumerate(ixyz):
            col = arr[names[j]]
            xyz[:, c] = col[:, 0] if col.ndim == 2 else col
    else:
        xyz = _pcd_compressed(buf, pos, npts, codes, counts, ixyz, ctx)
    return _finalize(xyz, ctx, where=lambda k: f"PCD point {k} (0-based)", drop_nonfinite=True)


def _pcd_ascii(
    buf: bytes | bytearray, pos: int, npts: int, counts: list[int], ixyz: list[int], hlines: int, ctx: _Ctx
) -> np.ndarray:
    text = _decode_text(buf[pos:], ctx, "ASCII PCD body", base_offset=pos)
    lines = text.split("\n")
    rows, index, nxt = _take_rows(lines, 0, npts)
    if len(rows) < npts:
        raise ctx.bad(
            f"PCD header declares {npts} points but the ASCII body holds only {len(rows)} rows (truncated upload?)"
        )
    extra = next((i for i in range(nxt, len(lines)) if lines[i].strip()), None)
    if extra is not None:
        raise ctx.bad(
            f"PCD header declares {npts} points but the ASCII body has more rows (line {hlines + extra + 1})"
        )
    starts = np.cumsum([0] + counts)
    arr = _parse_rows(rows, int(starts[-1]), None, lambda k: hlines + index(k) + 1, ctx)
    return arr[:, [int(starts[j]) for j in ixyz]]


def _pcd_compressed(
    buf: bytes | bytearray, pos: int, npts: int, codes: list[str], counts: list[int], ixyz: list[int], ctx: _Ctx
) -> np.ndarray:
    total = len(buf)
    if total - pos < 8:
        raise ctx.bad(
            f"PCD binary_compressed body is {total - pos} bytes; it needs at least the 8-byte size header"
        )
    csize, usize = struct.unpack_from("<II", buf, pos)
    sizes = [np.dtype(c).itemsize * k for c, k in zip(codes, counts)]
    expected = npts * sum(sizes)
    if usize != expected:
        raise ctx.bad(
            f"PCD binary_compressed header says {usize} uncompressed bytes but {npts} points x "
            f"{sum(sizes)} bytes per point = {expected}"
        )
    avail = total - pos - 8
    if csize > avail:
        raise ctx.bad(
            f"PCD binary_compressed header says {csize} compressed bytes but only {avail} follow (truncated upload?)"
        )
    if npts == 0:
        return np.empty((0, 3), dtype=np.float64)
    if expected > ctx.decompress_limit:   # a small LZF body can expand without bound (bench/reliability found it)
        raise ctx.too_large(
            f"PCD binary_compressed body would expand to {expected} bytes; the limit is {ctx.decompress_limit}"
        )
    raw = lzf_decompress(memoryview(buf)[pos + 8 : pos + 8 + csize], expected, ctx=ctx)
    # field-by-field (SoA): all points' values of field 0, then field 1, ...
    xyz = np.empty((npts, 3), dtype=np.float64)
    starts = np.cumsum([0] + sizes) * npts
    for c, j in enumerate(ixyz):
        col = np.frombuffer(raw, dtype=codes[j], count=npts * counts[j], offset=int(starts[j]))
        xyz[:, c] = col[:: counts[j]]
    return xyz


def lzf_decompress(src: bytes | bytearray | memoryview, expected: int, *, ctx: _Ctx | None = None) -> bytearray:
    """Decompress a raw LZF stream (liblzf format) that must yield exactly ``expected`` bytes.

    Control byte ``c``: ``c < 32`` -> copy ``c + 1`` literal bytes; otherwise a back-reference of length
    ``(c >> 5) + 2`` (``c >> 5 == 7``: plus the next byte) at distance ``((c & 31) << 8) + next byte + 1``.
    Raises BadInput on malformed streams (overrun input, reference before the start, wrong size)."""
    ctx = ctx or _make_ctx("cloud", DEFAULT_MAX_POINTS, 0)
    data = bytes(src)
    n = len(data)
    out = bytearray()
    ip = 0

    def bad(msg: str) -> BadInput:
        return ctx.bad(f"corrupt LZF data in the PCD binary_compressed body at compressed offset {ip}: {msg}")

    while ip < n:
        ctrl = data[ip]
        ip += 1
        if ctrl < 32:
            ln = ctrl + 1
            if ip + ln > n:
                raise bad(f"a literal run of {ln} bytes overruns the {n}-byte input")
            out += data[ip : ip + ln]
            ip += ln
        else:
            ln = ctrl >> 5
            if ln == 7:
                if ip >= n:
                    raise bad("the input ends inside a back-reference")
                ln += data[ip]
                ip += 1
            ln += 2
            if ip >= n:
                raise bad("the input ends inside a back-reference")
            dist = ((ctrl & 0x1F) << 8) + data[ip] + 1
            ip += 1
            op = len(out)
            ref = op - dist
            if ref < 0:
                raise bad(f"a back-reference points {dist} bytes back but only {op} bytes were produced")
            if dist >= ln:
                out += out[ref : ref + ln]
            else:  # overlapping copy: the last `dist` bytes repeat
                pat = out[ref:op]
                q, r = divmod(ln, dist)
                out += pat * q + pat[:r]
        if len(out) > expected:
            raise bad(f"the data decompresses to more than the expected {expected} bytes")
    if len(out) != expected:
        raise ctx.bad(
            f"corrupt LZF data in the PCD binary_compressed body: it decompresses to {len(out)} bytes, "
            f"expected {expected}"
        )
    return out


# ------------------------------------------------------------------------------------------------------------
# NPY / NPZ
# ------------------------------------------------------------------------------------------------------------


def _npy_header(fp: io.RawIOBase | io.BufferedIOBase | object, ctx: _Ctx, what: str) -> tuple[tuple, bool, np.dtype]:
    fmtmod = np.lib.format
    try:
        version = fmtmod.read_magic(fp)
    except Exception as exc:  # ValueError / EOF from numpy's reader
        raise ctx.bad(f"{what} is not a valid NPY file: {exc}") from None
    try:
        if version == (1, 0):
            shape, fortran, dtype = fmtmod.read_array_header_1_0(fp)
        elif version == (2, 0):
            shape, fortran, dtype = fmtmod.read_array_header_2_0(fp)
        else:
            raise ctx.unsupported(
                f"{what} uses NPY format version {version[0]}.{version[1]}; 1.0 and 2.0 are supported"
            )
    except DiffRegError:
        raise
    except Exception as exc:  # numpy raises ValueError/SyntaxError/TypeError/... for malformed headers
        msg = str(exc)
        if "pickle" in msg.lower() or "object" in msg.lower():
            raise ctx.bad(f"{what} holds Python objects, which need pickle; pickled arrays are not accepted") from None
        raise ctx.bad(f"{what} has a malformed NPY header: {_short(msg, 160)}") from None
    if dtype.hasobject:
        raise ctx.bad(f"{what} has dtype {dtype} (Python objects, needs pickle); pickled arrays are not accepted")
    return shape, bool(fortran), dtype


def _npy_rows(shape: tuple, dtype: np.dtype, ctx: _Ctx, what: str) -> tuple[tuple, int]:
    """Validate shape/dtype before any data is read; -> (effective shape, number of points)."""
    eff = tuple(int(s) for s in shape)
    if any(s < 0 for s in eff):
        raise ctx.bad(f"{what} header declares a negative dimension in shape {tuple(shape)}")
    if dtype.names:
        while len(eff) > 1 and eff[0] == 1:
            eff = eff[1:]
        if len(eff) != 1:
            raise ctx.bad(f"{what}: a structured array must be 1-D (N,), got shape {tuple(shape)}")
        lowered = {nm.lower(): nm for nm in dtype.names}
        missing = [a for a in "xyz" if a not in dtype.names and a not in lowered]
        if missing:
            raise ctx.bad(
                f"{what}: structured array has no field(s) {', '.join(missing)} (fields: {', '.join(dtype.names)})"
            )
        for a in "xyz":
            sub = dtype.fields[a if a in dtype.names else lowered[a]][0]
            if sub.shape or sub.kind not in "iuf":
                raise ctx.bad(f"{what}: structured field '{a}' has dtype {sub}; a numeric scalar is needed")
        return eff, eff[0]
    if dtype.subdtype is not None:
        raise ctx.bad(f"{what}: sub-array dtype {dtype} is not supported; save a plain (N, 3) array")
    if dtype.kind == "c":
        raise ctx.bad(f"{what} has complex dtype {dtype}; coordinates must be real numbers")
    if dtype.kind not in "iuf":
        raise ctx.bad(f"{what} has dtype {dtype}; a numeric (integer or float) array of shape (N, 3) is needed")
    while len(eff) > 2 and eff[0] == 1:
        eff = eff[1:]
    if len(eff) != 2:
        raise ctx.bad(f"{what} has shape {tuple(shape)} ({len(shape)}-D); an array of shape (N, 3) is needed")
    if eff[1] < 3:
        hint = " (transposed? try arr.T)" if eff[0] >= 3 and eff[1] < 3 else ""
        raise ctx.bad(f"{what} has shape {tuple(shape)}; an array of shape (N, 3) or (N, >=3) is needed{hint}")
    return eff, eff[0]


def _array_xyz(arr: np.ndarray) -> np.ndarray:
    if arr.dtype.names:
        lowered = {nm.lower(): nm for nm in arr.dtype.names}
        cols = [arr[a if a in arr.dtype.names else lowered[a]] for a in "xyz"]
        out = np.empty((arr.shape[0], 3), dtype=np.float64)
        for c, col in enumerate(cols):
            out[:, c] = col
        return out
    return arr[:, :3]


def _parse_npy(buf: bytes | bytearray, ctx: _Ctx) -> np.ndarray:
    fp = io.BytesIO(buf)
    shape, fortran, dtype = _npy_header(fp, ctx, "the NPY upload")
    eff, n = _npy_rows(shape, dtype, ctx, "the NPY array")
    ctx.check_declared(n, f"the NPY header (shape {tuple(shape)})")
    offset = fp.tell()
    if any(int(d) > np.iinfo(np.intp).max for d in eff):   # e.g. (0, 2**170): numpy cannot even reshape it
        raise ctx.bad(f"the NPY header declares shape {tuple(shape)}, with a dimension numpy cannot index")
    count = math.prod(eff)
    need = count * dtype.itemsize
    avail = len(buf) - offset
    if avail < need:
        raise ctx.bad(
            f"the NPY header declares shape {tuple(shape)} of {dtype} ({need} bytes) but only {avail} bytes "
            "of data follow (truncated upload?)"
        )
    arr = np.frombuffer(buf, dtype=dtype, count=count, offset=offset).reshape(eff, order="F" if fortran else "C")
    return _finalize(_array_xyz(arr), ctx, where=lambda k: f"NPY row {k} (0-based)")


def _parse_npz(buf: bytes | bytearray, ctx: _Ctx) -> np.ndarray:
    try:
        zf = zipfile.ZipFile(io.BytesIO(buf))
        infos = [i for i in zf.infolist() if i.filename.endswith(".npy")]
    except Exception as exc:  # zipfile raises BadZipFile, ValueError, OSError, struct.error, ...
        raise ctx.bad(f"the NPZ upload is not a valid zip archive: {_short(str(exc), 160)}") from None
    keys = {i.filename[:-4]: i for i in infos}
    if not keys:
        raise ctx.bad("the NPZ archive holds no .npy arrays")
    if "points" in keys:
        key = "points"
    elif "xyz" in keys:
        key = "xyz"
    elif len(keys) == 1:
        key = next(iter(keys))
    else:
        shown = ", ".join(sorted(keys)[:10]) + (" ..." if len(keys) > 10 else "")
        raise ctx.bad(
            f"the NPZ archive holds {len(keys)} arrays ({shown}) and none is named 'points' or 'xyz'; "
            "name the point array 'points'"
        )
    what = f"NPZ array '{key}'"
    try:
        with zf.open(keys[key]) as fp:
            shape, fortran, dtype = _npy_header(fp, ctx, what)
            eff, n = _npy_rows(shape, dtype, ctx, what)
            ctx.check_declared(n, f"the {what} header (shape {tuple(shape)})")
            count = math.prod(eff)
            need = count * dtype.itemsize
            if need > ctx.decompress_limit:
                raise ctx.too_large(
                    f"the {what} holds {need} bytes of data; the decompression limit is {ctx.decompress_limit}"
                )
            data = fp.read(need)
    except DiffRegError:
        raise
    except Exception as exc:  # corrupt deflate stream, CRC mismatch, encrypted member, ...
        raise ctx.bad(f"the {what} could not be read from the zip archive: {_short(str(exc), 160)}") from None
    if len(data) < need:
        raise ctx.bad(
            f"the {what} header declares shape {tuple(shape)} of {dtype} ({need} bytes) but the member holds only "
            f"{len(data)} bytes of data (truncated?)"
        )
    arr = np.frombuffer(data, dtype=dtype, count=count).reshape(eff, order="F" if fortran else "C")
    return _finalize(_array_xyz(arr), ctx, where=lambda k: f"{what} row {k} (0-based)")


# ------------------------------------------------------------------------------------------------------------
# LAS / LAZ
# ------------------------------------------------------------------------------------------------------------

# Public header block offsets (ASPRS LAS 1.0-1.5, little endian).  The fixed part is read here, before laspy
# sees the file, so that the point count, the VLR count and the LAZ chunk table are bounded by the upload's
# size: laspy loops over a declared VLR count without checking for the end of the data, and lazrs aborts the
# whole process (not an exception) when a chunk table declares billions of chunks.
_LAS_VERSION = 24  # u8 major, u8 minor
_LAS_HEADER_SIZE = 94  # u16 header size, u32 offset to point data, u32 number of VLRs
_LAS_PF_ID = 104  # u8 point data format id (bit 7 set, bit 6 clear: LASzip-compressed)
_LAS_REC_LEN = 105  # u16 point data record length
_LAS_LEGACY_COUNT = 107  # u32 legacy number of point records
_LAS_SCALES = 131  # 3 x f8 scale factors, then 3 x f8 offsets
_LAS_COUNT_64 = 247  # u64 number of point records (LAS >= 1.4)
_LAS_MIN_HEADER = {0: 227, 1: 227, 2: 227, 3: 235, 4: 375, 5: 393}  # by minor version
_LAS_VLR_HEADER = 54  # bytes of a VLR header (the record data follows)
_LAS_CHUNK_POINTS = 1 << 18  # points decoded per laspy read (bounds the raw record buffer)


def _las_compressed(point_format_id: int) -> bool:
    """LASzip's marker: bit 7 of the point data format id set and bit 6 clear (laspy's rule)."""
    return bool(point_format_id & 0x80) and not point_format_id & 0x40


def _parse_las(buf: bytes | bytearray, ctx: _Ctx) -> np.ndarray:
    """LAS / LAZ -> float64 xyz = integer record * scale + offset (georeferenced coordinates keep full
    precision; nothing passes through float32).  The header is validated against the upload's size before
    laspy reads it, the declared point count is checked against ``max_points`` before any point record is
    decoded, and point records are decoded in chunks of ``_LAS_CHUNK_POINTS``."""
    total = len(buf)
    if bytes(buf[:4]) != _LAS_MAGIC:
        raise ctx.bad(f"the {ctx.fmt} upload does not start with the 'LASF' signature (not a LAS/LAZ file?)")
    if total < _LAS_MIN_HEADER[0]:
        raise ctx.bad(
            f"the {ctx.fmt} header is truncated: the upload has {total} bytes, a LAS header needs at least "
            f"{_LAS_MIN_HEADER[0]}"
        )
    major, minor = buf[_LAS_VERSION], buf[_LAS_VERSION + 1]
    if major != 1 or minor not in _LAS_MIN_HEADER:
        raise ctx.unsupported(f"LAS version {major}.{minor} is not supported (1.0 to 1.5 are)")
    header_size, offset, nvlrs = struct.unpack_from("<HII", buf, _LAS_HEADER_SIZE)
    pf_id = buf[_LAS_PF_ID]
    (rec_len,) = struct.unpack_from("<H", buf, _LAS_REC_LEN)
    if header_size < _LAS_MIN_HEADER[minor]:
        raise ctx.bad(
            f"the LAS {major}.{minor} header declares a header size of {header_size} bytes; this version needs "
            f"at least {_LAS_MIN_HEADER[minor]}"
        )
    if total < header_size:
        raise ctx.bad(f"the {ctx.fmt} header is truncated: it declares {header_size} bytes, the upload has {total}")
    if minor >= 4:
        (count,) = struct.unpack_from("<Q", buf, _LAS_COUNT_64)
    else:
        (count,) = struct.unpack_from("<I", buf, _LAS_LEGACY_COUNT)
    ctx.check_declared(count, f"the {ctx.fmt} header (number of point records)")
    if not header_size <= offset <= total:
        raise ctx.bad(
            f"the {ctx.fmt} header puts the point data at offset {offset}, outside the upload "
            f"(header {header_size} bytes, upload {total} bytes; truncated?)"
        )
    if nvlrs * _LAS_VLR_HEADER > offset - header_size:
        raise ctx.bad(
            f"the {ctx.fmt} header declares {nvlrs} variable-length records but only {offset - header_size} "
            f"bytes lie between the header and the point data (each record needs {_LAS_VLR_HEADER})"
        )
    scale_off = struct.unpack_from("<6d", buf, _LAS_SCALES)
    scales, offsets = np.array(scale_off[:3]), np.array(scale_off[3:])
    if not (np.isfinite(scales).all() and np.isfinite(offsets).all() and (scales != 0).all()):
        raise ctx.bad(
            f"the {ctx.fmt} header has unusable scale factors {tuple(scales.tolist())} / offsets "
            f"{tuple(offsets.tolist())} (they must be finite and the scales non-zero)"
        )
    compressed = _las_compressed(pf_id)
    if compressed:
        _laz_check_chunk_table(buf, offset, count, ctx)
    elif total < offset + count * rec_len:
        avail = total - offset
        raise ctx.bad(
            f"the {ctx.fmt} header declares {count} points ({rec_len} bytes each, {count * rec_len} bytes) but "
            f"the point data holds only {avail} bytes from offset {offset}, i.e. "
            f"{avail // rec_len if rec_len else 0} complete points (truncated upload?)"
        )
    laspy = _import_laspy(ctx, compressed)
    try:
        backend = laspy.LazBackend.Lazrs  # single-threaded: the service parallelises across requests
        selection = laspy.DecompressionSelection.XY_RETURNS_CHANNEL | laspy.DecompressionSelection.Z
        reader = laspy.LasReader(
            io.BytesIO(buf), closefd=False, laz_backend=backend, read_evlrs=False, decompression_selection=selection
        )
        header = reader.header
        size = header.point_format.size
        if compressed:
            _laz_check_item_size(header, size, ctx)
    except DiffRegError:
        raise
    except MemoryError:
        raise
    except BaseException as exc:  # laspy raises LaspyException / ValueError / ...; lazrs may panic
        _reraise_interrupts(exc)
        raise ctx.bad(f"corrupt {ctx.fmt} header: {_short(str(exc) or type(exc).__name__, 200)}") from None
    if int(header.point_count) != count or size != rec_len:  # laspy must agree with the pre-check
        raise ctx.bad(
            f"the {ctx.fmt} header is inconsistent: {header.point_count} points of {size} bytes read by laspy vs "
            f"{count} points of {rec_len} bytes declared"
        )
    ints = np.empty((count, 3), dtype=np.int32)
    done = 0
    try:
        while done < count:
            pts = reader.read_points(min(_LAS_CHUNK_POINTS, count - done))
            k = len(pts)
            if k == 0:
                break
            ints[done : done + k, 0] = pts.X
            ints[done : done + k, 1] = pts.Y
            ints[done : done + k, 2] = pts.Z
            done += k
    except DiffRegError:
        raise
    except MemoryError:
        raise
    except BaseException as exc:
        _reraise_interrupts(exc)
        raise ctx.bad(
            f"corrupt or truncated {ctx.fmt} point data: decoding failed after {done} of {count} points "
            f"({_short(str(exc) or type(exc).__name__, 200)})"
        ) from None
    if done < count:
        raise ctx.bad(
            f"the {ctx.fmt} header declares {count} points but the data holds only {done} (truncated upload?)"
        )
    xyz = ints.astype(np.float64)
    xyz *= scales
    xyz += offsets
    return _finalize(xyz, ctx, where=lambda k: f"{ctx.fmt} point {k} (0-based)")


def _import_laspy(ctx: _Ctx, compressed: bool) -> ModuleType:
    """The laspy module (imported on first use: the other formats do not need it)."""
    try:
        import laspy
    except ImportError:
        raise ctx.unsupported("LAS/LAZ input needs the 'laspy' package, which is not installed") from None
    if compressed and not laspy.LazBackend.Lazrs.is_available():
        raise ctx.unsupported("LAZ input needs the 'lazrs' package (laspy's LAZ backend), which is not installed")
    return laspy


def _reraise_interrupts(exc: BaseException) -> None:
    """Let KeyboardInterrupt / SystemExit / GeneratorExit through; everything else (including pyo3's
    ``PanicException``, a BaseException raised when the Rust decoder panics) becomes BadInput."""
    if isinstance(exc, (KeyboardInterrupt, SystemExit, GeneratorExit)):
        raise exc


def _laz_check_chunk_table(buf: bytes | bytearray, offset: int, count: int, ctx: _Ctx) -> None:
    """Bound the LAZ chunk count before lazrs allocates its chunk table (16 bytes per declared chunk; an
    allocation failure there aborts the process).  Every chunk holds at least one point and one byte, so more
    chunks than points or than upload bytes is corruption.  The first 8 bytes of the point data are the
    chunk table's offset; -1 means it is stored in the upload's last 8 bytes (streaming writers)."""
    total = len(buf)
    if total < offset + 8:
        raise ctx.bad(
            f"the {ctx.fmt} point data is truncated: it holds {total - offset} bytes, the chunk table offset alone "
            "needs 8"
        )
    (table,) = struct.unpack_from("<q", buf, offset)
    if table == -1 and total >= offset + 16:
        (table,) = struct.unpack_from("<q", buf, total - 8)
    if offset + 8 <= table <= total - 8:  # out of range: lazrs cannot read the table and reports an error
        (nchunks,) = struct.unpack_from("<I", buf, table + 4)
        if nchunks > max(count, 1) or nchunks > total:
            raise ctx.bad(f"the {ctx.fmt} chunk table declares {nchunks} chunks for {count} points (corrupt file)")


def _laz_check_item_size(header: object, size: int, ctx: _Ctx) -> None:
    """The LASzip VLR's record layout must match the header's record length: laspy sizes its decode buffer
    from the VLR, so a corrupt VLR could otherwise ask for gigabytes."""
    import lazrs

    found = header.vlrs.get("LasZipVlr")  # type: ignore[attr-defined]
    if not found:
        raise ctx.bad(f"the {ctx.fmt} point format is marked compressed but the file has no LASzip VLR")
    item = int(lazrs.LazVlr(found[0].record_data).item_size())
    if item != size:
        raise ctx.bad(f"the {ctx.fmt} LASzip VLR describes {item}-byte point records, the header {size}-byte ones")



# ------------------------------------------------------------------------------------------------------------
# JSON
# ------------------------------------------------------------------------------------------------------------


def _parse_points_json(value: object, ctx: _Ctx) -> np.ndarray:
    if not isinstance(value, (list, tuple)):
        raise ctx.bad(f"expected a JSON list of [x, y, z] points, got {type(value).__name__}")
    if len(value) > ctx.max_points:
        raise ctx.too_large(f"the JSON list holds {len(value)} points; the limit is {ctx.max_points}")
    fast = (int, float)
    for i, row in enumerate(value):
        if not isinstance(row, (list, tuple)):
            raise ctx.bad(f"point {i} (0-based) is {type(row).__name__} {reprlib.repr(row)}; expected [x, y, z]")
        if len(row) != 3:
            raise ctx.bad(f"point {i} (0-based) has {len(row)} values; expected exactly 3 ([x, y, z])")
        for j, v in enumerate(row):
            t = type(v)
            if t in fast:
                continue
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real):
                raise ctx.bad(
                    f"point {i} (0-based), coordinate {'xyz'[j]} is {t.__name__} {reprlib.repr(v)}; expected a number"
                )
    try:
        arr = np.array(value, dtype=np.float64).reshape(-1, 3)
    except OverflowError:
        big = next(
            (i, j) for i, row in enumerate(value) for j, v in enumerate(row) if isinstance(v, int) and abs(v) > 2**1023
        )
        raise ctx.bad(f"point {big[0]} (0-based), coordinate {'xyz'[big[1]]} is too large for a float") from None
    return _finalize(arr, ctx)


# ------------------------------------------------------------------------------------------------------------
# units, degenerate geometry, point spacing (pure helpers on a parsed (N, 3) cloud; parse_cloud applies none)
# ------------------------------------------------------------------------------------------------------------

#: Length units accepted by :func:`apply_units` (case-insensitive), and their factors to metres.
UNITS: tuple[str, ...] = ("m", "cm", "mm")
_UNIT_FACTORS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001}

#: :func:`scale_warning` bounds on the bounding-box diagonal, in metres: larger suggests millimetre or
#: centimetre coordinates declared as metres, smaller suggests a conversion applied to metre coordinates.
SCALE_WARN_MAX_M = 500.0
SCALE_WARN_MIN_M = 0.05

#: Points closer than this (metres) are the same point (:func:`check_geometry`, :func:`estimate_spacing`).
IDENTICAL_TOL_M = 1e-9
#: :func:`check_geometry`: colinear when the second PCA eigenvalue is below this fraction of the first
#: (the spread across the line is below 0.1 % of the spread along it, in standard deviations).
COLINEAR_RATIO = 1e-6
#: :func:`is_planar`: planar when the third PCA eigenvalue is below this fraction of the second (the
#: thickness is below ~3 % of the narrower in-plane spread, in standard deviations: a scanned floor or wall
#: with centimetre noise is planar, a table with objects on it is not).
PLANAR_RATIO = 1e-3

_COV_CHUNK = 1 << 20  # rows per block when accumulating the covariance (bounds the centred copy)
_SPACING_MAX_K = 1024  # neighbours searched per sampled point for one that is not a duplicate


def _cloud_array(points: object, field: str) -> np.ndarray:
    """``points`` as an (N, 3) finite float64 array (no copy when it already is one), else BadInput."""
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        msg = f"{field}: expected an (N, 3) array of coordinates ({_short(str(exc), 120)})"
        raise BadInput(msg, field=field) from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise BadInput(f"{field}: expected an (N, 3) array of coordinates, got shape {arr.shape}", field=field)
    if not np.isfinite(arr).all():
        raise BadInput(f"{field}: the coordinates contain NaN or infinity", field=field)
    return arr


def apply_units(points: np.ndarray, units: str, *, field: str = "units") -> np.ndarray:
    """(N, 3) coordinates in ``units`` -> a new (N, 3) float64 array in metres; the input is not modified.

    ``units`` is one of ``UNITS`` ("m", "cm", "mm"; case and surrounding spaces are ignored).  Anything else
    raises BadInput naming ``field`` and the allowed values; so does an array that is not (N, 3) and finite.
    """
    key = units.strip().lower() if isinstance(units, str) else None
    if key not in _UNIT_FACTORS:
        raise BadInput(
            f"{field}: unknown length unit {reprlib.repr(units)}; allowed values: {', '.join(UNITS)}", field=field
        )
    return _cloud_array(points, field) * _UNIT_FACTORS[key]


def scale_warning(
    points: np.ndarray, *, max_m: float = SCALE_WARN_MAX_M, min_m: float = SCALE_WARN_MIN_M
) -> str | None:
    """A human-readable warning when the extent of a cloud (in metres, i.e. after :func:`apply_units`)
    suggests wrong units, else None.

    The measure is the bounding-box diagonal (position does not matter: georeferenced coordinates far from
    the origin are fine).  Above ``max_m`` (500 m) the coordinates are probably millimetres or centimetres
    declared as metres; below ``min_m`` (5 cm) a unit conversion was probably applied to metre coordinates.
    An empty cloud gives None.  Raises BadInput only for an array that is not (N, 3) and finite.
    """
    arr = _cloud_array(points, "cloud")
    if arr.shape[0] == 0:
        return None
    diag = float(np.linalg.norm(arr.max(axis=0) - arr.min(axis=0)))
    if diag > max_m:
        return (
            f"the cloud's bounding box is {diag:.4g} m across (diagonal), more than {max_m:g} m; if its coordinates "
            f"are millimetres or centimetres, declare units 'mm' ({diag / 1000:.4g} m across) or 'cm' "
            f"({diag / 100:.4g} m across)"
        )
    if diag < min_m:
        return (
            f"the cloud's bounding box is only {diag:.4g} m across (diagonal), less than {min_m:g} m; if its "
            "coordinates are already metres, declare units 'm' (a 'cm' or 'mm' declaration divides them by 100 "
            "or 1000)"
        )
    return None


def _pca_eigenvalues(arr: np.ndarray) -> np.ndarray:
    """Eigenvalues of the (biased) covariance of an (N >= 1, 3) array, descending, clipped at 0.  Centred
    on the mean before the products (precise for coordinates far from the origin), in blocks of rows."""
    n = arr.shape[0]
    mean = arr.mean(axis=0)
    cov = np.zeros((3, 3))
    for s in range(0, n, _COV_CHUNK):
        c = arr[s : s + _COV_CHUNK] - mean
        cov += c.T @ c
    cov /= n
    return np.clip(np.linalg.eigvalsh(cov)[::-1], 0.0, None)


def check_geometry(points: np.ndarray, field: str) -> None:
    """Raise BadInput (naming ``field``) when a cloud cannot be registered whatever the method:

    * no points;
    * all points identical: the bounding-box diagonal is at most ``IDENTICAL_TOL_M`` (1e-9 m);
    * colinear: the second PCA eigenvalue is below ``COLINEAR_RATIO`` (1e-6) of the first, so the rotation
      about the line is undetermined.

    Coplanar clouds (a floor, a wall) pass: they are often registrable; :func:`is_planar` says whether the
    user should be warned.  Also raises BadInput for an array that is not (N, 3) and finite.
    """
    arr = _cloud_array(points, field)
    n = arr.shape[0]
    if n == 0:
        raise BadInput(f"{field}: the cloud has no points", field=field)
    lo, hi = arr.min(axis=0), arr.max(axis=0)
    diag = float(np.linalg.norm(hi - lo))
    if diag <= IDENTICAL_TOL_M:
        raise BadInput(
            f"{field}: all {n} points are identical (within {IDENTICAL_TOL_M:g} m, at "
            f"({float(lo[0])!r}, {float(lo[1])!r}, {float(lo[2])!r})); a single location cannot be registered",
            field=field,
        )
    ev = _pca_eigenvalues(arr)
    if ev[1] < COLINEAR_RATIO * ev[0]:
        across = math.sqrt(ev[1] / ev[0]) if ev[0] > 0 else 0.0
        raise BadInput(
            f"{field}: the {n} points are colinear: they lie on a line (bounding-box diagonal {diag:.4g} m) and "
            f"spread across it by {across:.2g} of their spread along it (standard deviations); the rotation about "
            "that line cannot be determined",
            field=field,
        )


def is_planar(points: np.ndarray, *, ratio: float = PLANAR_RATIO) -> bool:
    """Whether a cloud lies (nearly) in one plane: its third PCA eigenvalue is at most ``ratio``
    (``PLANAR_RATIO``, 1e-3) times its second.  Degenerate clouds (fewer than 3 points, identical or colinear
    points, which :func:`check_geometry` rejects) lie in a plane too and give True.

    A planar cloud can be registered, but translations within the plane and the rotation about its normal
    rest on the outline and texture of the points alone: worth a warning.  Raises BadInput only for an
    array that is not (N, 3) and finite."""
    arr = _cloud_array(points, "cloud")
    if arr.shape[0] < 3:
        return True
    ev = _pca_eigenvalues(arr)
    if ev[1] < COLINEAR_RATIO * ev[0]:  # includes identical points (all eigenvalues 0)
        return True
    return bool(ev[2] <= ratio * ev[1])


def _row_hash(arr: np.ndarray) -> np.ndarray:
    """A 64-bit hash per row of an (N, 3) float64 array, from the coordinates' bits (-0.0 counts as 0.0):
    splitmix64's finaliser chained over x, y, z (uint64 arithmetic wraps)."""
    bits = np.ascontiguousarray(arr + 0.0).view(np.uint64)

    def mix(z: np.ndarray) -> np.ndarray:
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))

    return mix(mix(mix(bits[:, 0]) + bits[:, 1]) + bits[:, 2])


def _drop_exact_duplicates(arr: np.ndarray) -> np.ndarray:
    """``arr`` without repeated rows (first occurrences, in order); ``arr`` itself when there are none.
    Rows are compared by :func:`_row_hash`: a collision between distinct rows (probability about
    N^2 / 2^65, 7e-7 for 5 million points) drops one of them, harmless for a median spacing."""
    if arr.shape[0] < 2:
        return arr
    keys = _row_hash(arr)
    srt = np.sort(keys)
    if not (srt[1:] == srt[:-1]).any():
        return arr
    _, first = np.unique(keys, return_index=True)
    return arr[np.sort(first)]


def estimate_spacing(
    points: np.ndarray, sample: int = 2000, rng_seed: int | None = 0, *, field: str = "cloud"
) -> float:
    """The typical point spacing of a cloud, in its units: the median distance from a point to its nearest
    neighbour, over ``sample`` points drawn at random without replacement (all points when there are no
    more than ``sample``; ``rng_seed`` makes the draw reproducible, None draws fresh entropy).  A default
    voxel size for downsampling.

    Neighbours are searched in the whole cloud (scipy ``cKDTree``: O(N log N), about 1.5 s for a million
    points on one core), so subsampling does not inflate the result.  Duplicates do not count: exact copies
    are removed first (a kd-tree query scans a leaf of identical points linearly, so a million copies of one
    point would take minutes), and a point's neighbour is the nearest point farther than ``IDENTICAL_TOL_M``;
    a cloud with every point stored twice has the spacing of the cloud without the copies.  Sampled points
    with more than ``_SPACING_MAX_K`` near-copies are left out of the median.

    Raises BadInput for fewer than 2 points, when no sampled point has a distinct neighbour (all points
    identical), for a ``sample`` that is not a positive integer, or for an array that is not (N, 3) and
    finite.
    """
    if isinstance(sample, bool) or not isinstance(sample, numbers.Integral) or sample < 1:
        raise BadInput(f"{field}: sample must be a positive integer, got {sample!r}", field=field)
    arr = _cloud_array(points, field)
    n = arr.shape[0]
    if n < 2:
        raise BadInput(f"{field}: estimating the point spacing needs at least 2 points, got {n}", field=field)
    from scipy.spatial import cKDTree  # lazily: parsing alone does not need scipy

    arr = _drop_exact_duplicates(arr)
    n = arr.shape[0]
    if n < 2:
        raise BadInput(
            f"{field}: cannot estimate the point spacing: all points are identical (one distinct point)", field=field
        )
    tree = cKDTree(arr, balanced_tree=False, compact_nodes=False)  # ~2x faster to build; queries are few
    if n <= sample:
        queries = arr
    else:
        queries = arr[np.random.default_rng(rng_seed).choice(n, size=int(sample), replace=False)]
    nearest = np.full(queries.shape[0], np.inf)
    todo = np.arange(queries.shape[0])
    k = 2  # the point itself, then its nearest neighbour
    while todo.size:
        kk = min(k, n)
        dist, _ = tree.query(queries[todo], k=kk)
        dist = dist.reshape(todo.size, kk)
        distinct = dist > IDENTICAL_TOL_M
        found = distinct.any(axis=1)
        first = np.argmax(distinct, axis=1)
        nearest[todo[found]] = dist[found, first[found]]
        todo = todo[~found]
        if kk >= min(n, _SPACING_MAX_K):
            break
        k *= 8
    nearest = nearest[np.isfinite(nearest)]
    if nearest.size == 0:
        raise BadInput(
            f"{field}: cannot estimate the point spacing: no sampled point has a distinct neighbour "
            f"(all points identical within {IDENTICAL_TOL_M:g} m?)",
            field=field,
        )
    return float(np.median(nearest))
