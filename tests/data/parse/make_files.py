"""Writes the small LAS / LAZ fixtures next to this script; tests/service/test_parse.py reads them.

    cd <repo> && .venv/bin/python tests/data/parse/make_files.py

* ``spec_pf0_v12.las``: LAS 1.2, point format 0, built byte by byte from the ASPRS specification with
  ``struct`` (not by laspy, so the reader is checked against the format, not against its own writer).  One
  VLR before the points; X/Y/Z span the whole int32 range at offsets (500000, 4000000, 100), with z scaled
  by 0.01 and x/y by 0.001.  Byte-for-byte reproducible: the test regenerates it and compares.
* ``laspy_pf3_v12.laz`` and ``laspy_pf6_v14.laz``: LASzip-compressed by laspy with the lazrs backend
  (point formats 3 and 6, the second with an extra-bytes dimension).  laspy stamps the creation date, so
  these are not byte-reproducible; the test compares their coordinates with :func:`expected_xyz`.

:func:`expected_xyz` gives every file's coordinates as float64 (int record * scale + offset).
"""
from __future__ import annotations

import io
import struct
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
OFFSETS = (500000.0, 4000000.0, 100.0)
SPEC_SCALES = (0.001, 0.001, 0.01)
LASPY_SCALES = (0.001, 0.001, 0.001)
I32_MIN, I32_MAX = -(2**31), 2**31 - 1


def spec_records() -> np.ndarray:
    """(7, 3) int32 X/Y/Z records of the spec-built file: extremes of the int32 range and small values."""
    return np.array(
        [[0, 0, 0], [1, -1, 1], [I32_MAX, I32_MIN, 12345], [I32_MIN, I32_MAX, -12345],
         [123456789, -987654321, 7], [-5, 5, I32_MAX], [42, 4242, I32_MIN]],
        dtype=np.int32,
    )  # fmt: skip


def laspy_records(n: int, seed: int) -> np.ndarray:
    """(n, 3) int32 records of a laspy-written file: +-50 m around the offsets at 1 mm resolution."""
    return np.random.default_rng(seed).integers(-50_000, 50_001, size=(n, 3)).astype(np.int32)


LASPY_FILES = {"laspy_pf3_v12.laz": (3, "1.2", 200, 1, False), "laspy_pf6_v14.laz": (6, "1.4", 200, 2, True)}


def expected_xyz(name: str) -> np.ndarray:
    """The float64 coordinates stored in fixture ``name``."""
    if name == "spec_pf0_v12.las":
        recs, scales = spec_records(), SPEC_SCALES
    else:
        _, _, n, seed, _ = LASPY_FILES[name]
        recs, scales = laspy_records(n, seed), LASPY_SCALES
    return recs.astype(np.float64) * np.array(scales) + np.array(OFFSETS)


def spec_las_bytes() -> bytes:
    """LAS 1.2 / point format 0 from the specification's public header block, VLR and point record layouts."""
    recs = spec_records()
    n = len(recs)
    xyz = expected_xyz("spec_pf0_v12.las")
    vlr_data = b"diffreg!"
    vlr = struct.pack("<H16sHH32s", 0, b"diffreg", 1, len(vlr_data), b"make_files.py test VLR") + vlr_data
    header_size, rec_len = 227, 20
    head = struct.pack(
        "<4sHH16sBB32s32sHHHIIBHI5I3d3d6d",
        b"LASF", 0, 0, bytes(16), 1, 2, b"diffreg", b"tests/data/parse/make_files.py", 1, 2026,
        header_size, header_size + len(vlr), 1, 0, rec_len, n, n, 0, 0, 0, 0,
        *SPEC_SCALES, *OFFSETS,
        xyz[:, 0].max(), xyz[:, 0].min(), xyz[:, 1].max(), xyz[:, 1].min(), xyz[:, 2].max(), xyz[:, 2].min(),
    )  # fmt: skip
    assert len(head) == header_size
    # X, Y, Z (i4), intensity (u2), return bits (u1), classification (u1), scan angle (i1), user data (u1),
    # point source id (u2)
    points = b"".join(
        struct.pack("<iiiHBBbBH", *map(int, r), 100 + i, 0b00001001, 2, -3, 0, 7) for i, r in enumerate(recs)
    )
    assert len(points) == n * rec_len
    return head + vlr + points


def laspy_laz_bytes(name: str) -> bytes:
    import laspy

    fmt, version, n, seed, extra = LASPY_FILES[name]
    header = laspy.LasHeader(point_format=fmt, version=version)
    if extra:
        header.add_extra_dim(laspy.ExtraBytesParams(name="range", type=np.float32))
    header.offsets = np.array(OFFSETS)
    header.scales = np.array(LASPY_SCALES)
    las = laspy.LasData(header)
    recs = laspy_records(n, seed)
    las.X, las.Y, las.Z = recs[:, 0], recs[:, 1], recs[:, 2]
    las.intensity = np.arange(n, dtype=np.uint16)
    if extra:
        las.range = np.linspace(0, 1, n, dtype=np.float32)
    buf = io.BytesIO()
    las.write(buf, do_compress=True, laz_backend=laspy.LazBackend.Lazrs)
    return buf.getvalue()


def main() -> int:
    (HERE / "spec_pf0_v12.las").write_bytes(spec_las_bytes())
    for name in LASPY_FILES:
        (HERE / name).write_bytes(laspy_laz_bytes(name))
    for p in sorted(HERE.glob("*.la[sz]")):
        print(f"{p.name}: {p.stat().st_size} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
