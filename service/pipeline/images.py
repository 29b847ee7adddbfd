"""Uploaded images for ``mode=image_to_cloud``: PNG / JPEG RGB, 16-bit PNG depth, pinhole intrinsics.

Contract (as ``service.pipeline.parse`` for clouds): every malformed upload raises a ``service.errors``
exception (BadInput 422, TooLarge 413) whose ``detail`` names the field and what was wrong; nothing else
escapes. The pixel count is read from the file header and checked against ``max_pixels`` *before* any
pixel is decoded, so a small file that declares a huge image (a decompression bomb) costs nothing.

Pillow (a dependency of matplotlib, in the service extra) decodes; no other image library is needed.
"""
from __future__ import annotations

import io
import logging
import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.errors import BadInput, DiffRegError, TooLarge

log = logging.getLogger(__name__)

DEFAULT_MAX_IMAGE_PIXELS = 4096 * 4096
MIN_SIDE = 16                            # two 8-pixel patches per side at least
IMAGE_FORMATS = ("PNG", "JPEG")
DEPTH_FORMATS = ("PNG",)
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8\xff"
_EXIF_ORIENTATION = 0x0112


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics, OpenCV convention (integer pixel centres): pixel (u, v) <-> ray ((u - cx) / fx,
    (v - cy) / fy, 1)."""

    fx: float
    fy: float
    cx: float
    cy: float

    def matrix(self) -> NDArray[np.float64]:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, s: float) -> "Intrinsics":
        """The same camera for an image resized by ``s`` (pixel centres map as (u + 0.5) s - 0.5)."""
        return Intrinsics(self.fx * s, self.fy * s, (self.cx + 0.5) * s - 0.5, (self.cy + 0.5) * s - 0.5)

    def as_dict(self) -> dict[str, float]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}


def check_intrinsics(k: Any, width: int, height: int, *, field: str = "intrinsics") -> Intrinsics:
    """{fx, fy, cx, cy} (a mapping or an object with those attributes) checked against the image size:
    finite, focal lengths > 0, principal point inside the image -> Intrinsics."""
    try:
        vals = {n: float(k[n] if isinstance(k, dict) else getattr(k, n)) for n in ("fx", "fy", "cx", "cy")}
    except (KeyError, AttributeError, TypeError, ValueError):
        raise BadInput(f"{field}: need a JSON object {{\"fx\": .., \"fy\": .., \"cx\": .., \"cy\": ..}} "
                       "(pixels)", field=field) from None
    bad = [n for n, v in vals.items() if not math.isfinite(v)]
    if bad:
        raise BadInput(f"{field}: {', '.join(bad)} not finite", field=field)
    for n in ("fx", "fy"):
        if vals[n] <= 0:
            raise BadInput(f"{field}: {n} = {vals[n]} must be > 0 (pixels)", field=field)
    if not (0.0 <= vals["cx"] <= width and 0.0 <= vals["cy"] <= height):
        raise BadInput(f"{field}: principal point (cx, cy) = ({vals['cx']}, {vals['cy']}) is outside the "
                       f"{width}x{height} image; intrinsics are in pixels of the uploaded image", field=field)
    return Intrinsics(**vals)


def _open(data: bytes, formats: tuple[str, ...], field: str, max_pixels: int) -> Any:
    """Header only: -> an unloaded PIL image whose size has been checked."""
    from PIL import Image, UnidentifiedImageError

    if not isinstance(data, (bytes, bytearray)) or len(data) == 0:
        raise BadInput(f"{field}: empty upload", field=field)
    head = bytes(data[:8])
    if not (head.startswith(_PNG_MAGIC) or ("JPEG" in formats and head.startswith(_JPEG_MAGIC))):
        want = " or ".join(formats)
        raise BadInput(f"{field}: not a {want} file (starts with {head[:8]!r})", field=field)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)   # we apply our own, lower limit
            im = Image.open(io.BytesIO(data), formats=list(formats))
    except Image.DecompressionBombError as e:
        raise TooLarge(f"{field}: {e}", field=field) from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as e:
        raise BadInput(f"{field}: unreadable {' / '.join(formats)} header ({e})", field=field) from None
    w, h = im.size
    if w * h > max_pixels:
        raise TooLarge(f"{field}: {w}x{h} = {w * h} pixels; the limit is {max_pixels} (DIFFREG_MAX_IMAGE_PIXELS)",
                       field=field)
    if w < MIN_SIDE or h < MIN_SIDE:
        raise BadInput(f"{field}: {w}x{h} pixels; need at least {MIN_SIDE}x{MIN_SIDE}", field=field)
    return im


def _load(im: Any, field: str) -> None:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            im.load()
    except DiffRegError:
        raise
    except MemoryError:
        raise TooLarge(f"{field}: not enough memory to decode this image", field=field) from None
    except Exception as e:   # truncated or corrupt pixel data
        raise BadInput(f"{field}: corrupt image data ({type(e).__name__}: {e})", field=field) from None


def decode_image(data: bytes, *, field: str = "image", max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
                 ) -> tuple[NDArray[np.uint8], list[str]]:
    """PNG or JPEG bytes -> ((H, W, 3) uint8 RGB, warnings). Grey, palette and RGBA images are converted to
    RGB (alpha dropped); 16-bit and float images are refused. EXIF orientation is not applied: the
    intrinsics refer to the stored pixel grid (a warning says so when the file has a rotation tag)."""
    im = _open(data, IMAGE_FORMATS, field, max_pixels)
    notes: list[str] = []
    if im.mode in ("I", "I;16", "I;16B", "I;16L", "I;16N", "F"):
        raise BadInput(f"{field}: {im.format} image of mode {im.mode} (16-bit or float); send an 8-bit RGB "
                       "PNG or JPEG (a depth map goes in the 'depth' field)", field=field)
    try:
        orient = im.getexif().get(_EXIF_ORIENTATION, 1)
    except Exception:   # noqa: BLE001 - a broken EXIF block is not a reason to refuse the picture
        orient = 1
    if orient not in (None, 1):
        notes.append(f"{field}: EXIF orientation {orient} ignored; the intrinsics must refer to the stored "
                     "pixel grid")
    _load(im, field)
    try:
        rgb = im if im.mode == "RGB" else im.convert("RGB")
        arr = np.asarray(rgb, dtype=np.uint8)
    except DiffRegError:
        raise
    except Exception as e:  # noqa: BLE001
        raise BadInput(f"{field}: cannot convert mode {im.mode} to RGB ({e})", field=field) from None
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise BadInput(f"{field}: decoded to shape {arr.shape}, expected (H, W, 3)", field=field)
    return np.ascontiguousarray(arr), notes


def decode_depth(data: bytes, *, field: str = "depth", max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
                 ) -> NDArray[np.uint16]:
    """Single-channel 16-bit PNG -> (H, W) uint16 (0 = invalid). 8-bit and colour PNGs are refused: they
    cannot hold millimetres."""
    im = _open(data, DEPTH_FORMATS, field, max_pixels)
    if im.mode in ("L", "LA", "P", "1", "RGB", "RGBA"):
        raise BadInput(f"{field}: {im.mode} PNG (8 bits per channel); depth must be a single-channel 16-bit PNG "
                       "(e.g. millimetres with depth_scale=1000)", field=field)
    if im.mode not in ("I;16", "I;16B", "I;16L", "I;16N", "I"):
        raise BadInput(f"{field}: PNG of mode {im.mode}; depth must be a single-channel 16-bit PNG", field=field)
    _load(im, field)
    arr = np.asarray(im)
    if arr.ndim != 2:
        raise BadInput(f"{field}: decoded to shape {arr.shape}, expected (H, W)", field=field)
    if arr.dtype != np.uint16:
        if arr.min(initial=0) < 0 or arr.max(initial=0) > 65535:
            raise BadInput(f"{field}: values outside 0..65535", field=field)
        arr = arr.astype(np.uint16)
    return np.ascontiguousarray(arr)


def check_depth(depth: NDArray[np.uint16], image_shape: tuple[int, ...], min_points: int,
                *, field: str = "depth") -> int:
    """The depth map is registered to the image (same size) and has at least ``min_points`` valid (non-zero)
    pixels: -> the number of valid pixels."""
    h, w = image_shape[:2]
    if depth.shape != (h, w):
        raise BadInput(f"{field}: {depth.shape[1]}x{depth.shape[0]} pixels but the image is {w}x{h}; the depth "
                       "map must be registered to the image (same size, same intrinsics)", field=field)
    n = int(np.count_nonzero(depth))
    if n == 0:
        raise BadInput(f"{field}: every pixel is 0 (invalid); no depth to use", field=field)
    if n < min_points:
        raise BadInput(f"{field}: only {n} valid (non-zero) pixels; need at least {min_points}", field=field)
    return n
