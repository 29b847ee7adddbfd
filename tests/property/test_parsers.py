"""Property tests of the parsers' contract: for ANY input, ``parse_cloud`` / ``parse_points_json`` /
``sniff_format`` return a float64 (n, 3) finite C-contiguous array within the point limits, or raise a
``service.errors.DiffRegError`` subclass with a 4xx status, and nothing else (the production safety net that
turns stray exceptions into BadInput is switched off here, so a stray exception fails the test).

Bounded: ``max_examples`` per test is small for CI (scale with DIFFREG_PROPERTY_SCALE=10 for a longer run);
the long coverage-guided runs are tests/fuzz/ (bench/reliability.py --fuzz-seconds N).
"""
from __future__ import annotations

import gzip
import json
import os
import time
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from service.errors import BadInput, DiffRegError, TooLarge
from service.pipeline import parse as parse_mod
from service.pipeline.parse import DEFAULT_MAX_POINTS, SUPPORTED_FORMATS, parse_cloud, parse_points_json, sniff_format
from tests.property import formats as F

SCALE = max(1, int(os.environ.get("DIFFREG_PROPERTY_SCALE", "1")))


def bounded(n: int) -> settings:
    return settings(max_examples=n * SCALE, deadline=None, database=None, derandomize=SCALE == 1,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much])


FILENAMES = [f"cloud.{e}" for e in SUPPORTED_FORMATS] + [f"cloud.{e}.gz" for e in ("ply", "xyz", "pcd", "npy")] + [
    "cloud", "cloud.bin", "cloud.PLY", ".ply", "a.b.c.csv", "../../etc/passwd", "C:\\dir\\x.pcd", "", None]
LIMITS = st.tuples(st.sampled_from([1, 3, 10, 1000, DEFAULT_MAX_POINTS]), st.sampled_from([0, 1, 3, 100]))


@pytest.fixture(autouse=True, scope="module")
def no_safety_net():
    old = parse_mod._SAFETY_NET
    parse_mod._SAFETY_NET = False
    yield
    parse_mod._SAFETY_NET = old


def check_cloud(data: bytes, filename: str | None, max_points: int = DEFAULT_MAX_POINTS, min_points: int = 3
                ) -> np.ndarray | None:
    """The contract; -> the array, or None when a DiffRegError was raised."""
    try:
        out = parse_cloud(data, filename, field="source", max_points=max_points, min_points=min_points)
    except DiffRegError as e:
        assert 400 <= e.status < 500 and e.detail and e.detail.startswith("source"), repr(e)
        return None
    assert isinstance(out, np.ndarray) and out.dtype == np.float64 and out.ndim == 2 and out.shape[1] == 3
    assert out.flags.c_contiguous and np.isfinite(out).all()
    assert min_points <= len(out) <= max_points
    return out


# ------------------------------------------------------------------------------------------------------------
# any bytes, every extension
# ------------------------------------------------------------------------------------------------------------


@bounded(300)
@given(data=st.binary(max_size=2048), filename=st.sampled_from(FILENAMES), limits=LIMITS)
@example(data=b"ply\n", filename="x.ply", limits=(10, 3))
@example(data=b"\x93NUMPY", filename="x.npy", limits=(10, 3))
@example(data=b"PK\x03\x04", filename="x.npz", limits=(10, 3))
@example(data=b"LASF", filename="x.las", limits=(10, 3))
@example(data=b"\x1f\x8b", filename="x.ply.gz", limits=(10, 3))
@example(data=b"VERSION .7\nFIELDS x y z\n", filename=None, limits=(10, 3))
def test_any_bytes(data, filename, limits):
    check_cloud(data, filename, *limits)


@bounded(150)
@given(text=st.text(alphabet=st.sampled_from(list("0123456789.-+eE, ;\t\n\r#/naifNAIF xyz")), max_size=400),
       filename=st.sampled_from(["a.xyz", "a.csv", "a.txt", "a.pts", None, "a.ply", "a.pcd"]))
def test_numeric_looking_text(text, filename):
    check_cloud(text.encode(), filename, 1000, 1)


@bounded(100)
@given(data=st.binary(max_size=1024), filename=st.sampled_from(FILENAMES))
def test_sniff_format(data, filename):
    try:
        fmt = sniff_format(data, filename)
    except DiffRegError:
        return
    assert fmt in SUPPORTED_FORMATS


# ------------------------------------------------------------------------------------------------------------
# structured but corrupt inputs
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("strategy,filenames", [
    (F.ply_files(), ["a.ply", None]),
    (F.pcd_files(), ["a.pcd", None]),
    (F.text_files(), ["a.xyz", "a.csv", "a.pts", "a.txt", None]),
    (F.npy_files(), ["a.npy", None]),
    (F.npz_files(), ["a.npz", None]),
    (F.las_files(), ["a.las", "a.laz"]),
    (F.gzip_files(), ["a.ply.gz", "a.gz", None]),
], ids=["ply", "pcd", "text", "npy", "npz", "las", "gzip"])
def test_structured_corrupt(strategy, filenames):
    @bounded(120)
    @given(data=strategy, filename=st.sampled_from(filenames), limits=LIMITS)
    def inner(data, filename, limits):
        check_cloud(data, filename, *limits)

    inner()


@bounded(60)
@given(pts=F.point_arrays(min_n=3, max_n=30), which=st.sampled_from(["ply", "pcd", "xyz", "npy", "npz", "las"]))
def test_valid_files_round_trip(pts, which):
    """Sanity for the corrupt-input tests: the unmutated writers give files the parsers read back."""
    pts32 = pts.astype(np.float32).astype(np.float64)
    if which == "ply":
        data, tol = F.ply_bytes(pts32), 0
    elif which == "pcd":
        data, tol = F.pcd_bytes(pts32, "binary_compressed"), 0
    elif which == "xyz":
        data, tol = F.text_bytes(pts), 0
    elif which == "npy":
        data, tol = F.npy_bytes(pts), 0
    elif which == "npz":
        data, tol = F.npz_bytes({"points": pts}), 0
    else:
        pytest.importorskip("laspy")
        pts = np.round(pts / 1000, 3)                                        # mm grid, within int32 at 0.001
        data, tol = F.las_bytes(pts), 1e-9
    out = check_cloud(data, f"a.{which}", min_points=1)
    assert out is not None
    np.testing.assert_allclose(out, pts32 if which in ("ply", "pcd") else pts, rtol=0, atol=tol)


@pytest.mark.parametrize("data,filename,exc", [
    (F.ply_bytes(np.zeros((3, 3)), count=10**12), "a.ply", TooLarge),
    (F.ply_bytes(np.zeros((3, 3)), fmt="ascii", count=2**63 - 1), "a.ply", TooLarge),
    (F.ply_bytes(np.zeros((3, 3)), count=10**40), "a.ply", (TooLarge, BadInput)),
    (F.pcd_bytes(np.zeros((3, 3)), count=2**40), "a.pcd", TooLarge),
    (F.pcd_bytes(np.zeros((3, 3)), "binary_compressed", count=10**9), "a.pcd", TooLarge),
    (b"999999999999999999\n1 2 3\n", "a.pts", TooLarge),
    (F.npy_header("(99999999999, 3)") + bytes(64), "a.npy", TooLarge),
    (F.npy_header("(99999999999, 3)", version=2) + bytes(64), "a.npy", TooLarge),
    (F.zip_with("points.npy", F.npy_header("(1099511627776, 3)") + bytes(64)), "a.npz", TooLarge),
    (F.gzip_bytes(F.ply_bytes(np.zeros((3, 3)), count=10**15)), "a.ply.gz", TooLarge),
], ids=["ply-bin", "ply-ascii", "ply-40digits", "pcd", "pcd-compressed", "pts", "npy", "npy-v2", "npz", "gzip-ply"])
def test_huge_declared_counts_are_413_before_reading(data, filename, exc):
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(exc):
            parse_cloud(data, filename, max_points=1_000_000)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert time.perf_counter() - t0 < 2.0 and peak < 16 * 2**20, (time.perf_counter() - t0, peak)


def test_huge_las_count_is_413():
    pytest.importorskip("laspy")
    data = bytearray(F.las_bytes(np.zeros((3, 3))))
    data[107:111] = (2**32 - 1).to_bytes(4, "little")                       # legacy point count
    with pytest.raises(TooLarge):
        parse_cloud(bytes(data), "a.las", max_points=1_000_000)


def test_pickled_npy_is_refused_without_unpickling(tmp_path, monkeypatch):
    """An object array saved with allow_pickle=True must be refused on its header; pickle is never run."""
    import pickle

    class Boom:
        def __reduce__(self):
            return (os.system, (f"touch {tmp_path / 'pwned'}",))

    data = F.npy_bytes(np.array([Boom(), 1, 2], dtype=object), allow_pickle=True)
    monkeypatch.setattr(pickle, "loads", lambda *a, **k: pytest.fail("pickle.loads called"))
    for name in ("a.npy", None):
        with pytest.raises(BadInput, match="pickle"):
            parse_cloud(data, name)
    with pytest.raises(BadInput, match="pickle"):
        parse_cloud(F.zip_with("points.npy", data), "a.npz")
    assert not (tmp_path / "pwned").exists()


def test_gzip_bomb_stops_at_the_limit_without_inflating_everything():
    """1 GiB of zeros in ~1 MiB of gzip: refused (413) after at most limit + one chunk of output."""
    bomb = F.gzip_bomb(2**30)
    assert len(bomb) < 2 * 2**20
    limit = 8 * 2**20
    tracemalloc.start()
    try:
        with pytest.raises(TooLarge, match="decompress"):
            parse_cloud(bomb, "a.ply.gz", max_decompressed_bytes=limit)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 4 * limit, f"peak {peak} bytes: the stream was inflated far past the limit"
    with pytest.raises(TooLarge):                                            # the default limit (64 MiB) too
        parse_cloud(bomb, "a.ply.gz", max_points=1000)


def test_path_like_filenames_only_pick_the_parser():
    """Filenames are never opened: '../../etc/passwd' or absolute paths only choose a parser by extension."""
    pts = F.text_bytes(np.arange(30, dtype=float).reshape(10, 3))
    for name in ("../../etc/passwd", "/etc/passwd", "..\\..\\windows\\win.ini", "/dev/zero.xyz", "/proc/self/mem"):
        out = check_cloud(pts, name, min_points=1)
        assert out is not None and out.shape == (10, 3)
    with pytest.raises(DiffRegError):
        parse_cloud(b"\x00\x01binary", "/etc/shadow")


# ------------------------------------------------------------------------------------------------------------
# JSON points
# ------------------------------------------------------------------------------------------------------------

json_scalars = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=5),
                         st.integers(min_value=2**1023, max_value=2**1100))
json_values = st.recursive(json_scalars, lambda kids: st.one_of(st.lists(kids, max_size=6),
                                                              st.dictionaries(st.text(max_size=3), kids, max_size=3)),
                           max_leaves=40)
point_rows = st.lists(st.one_of(st.lists(st.one_of(st.floats(), st.integers(-2**70, 2**70)), min_size=3, max_size=3),
                                json_values), max_size=40)


def check_json(value, max_points=1000, min_points=3):
    try:
        out = parse_points_json(value, field="target", max_points=max_points, min_points=min_points)
    except DiffRegError as e:
        assert 400 <= e.status < 500 and e.detail.startswith("target"), repr(e)
        return None
    assert out.dtype == np.float64 and out.ndim == 2 and out.shape[1] == 3 and np.isfinite(out).all()
    assert min_points <= len(out) <= max_points and out.flags.c_contiguous
    return out


@bounded(300)
@given(value=st.one_of(json_values, point_rows), limits=LIMITS)
@example(value=[[1e308, 1e308, 1e308]] * 3, limits=(10, 3))
@example(value=[[2**1024, 0, 0]] * 3, limits=(10, 3))
@example(value=[[True, 0, 0]] * 3, limits=(10, 3))
def test_json_points(value, limits):
    check_json(value, *limits)


@bounded(100)
@given(value=json_values)
def test_json_points_through_json_text(value):
    """What the route does: json.loads of arbitrary text (NaN / Infinity literals included)."""
    try:
        text = json.dumps(value)
    except (ValueError, OverflowError):
        return
    check_json(json.loads(text))


def test_gzip_of_random_data_is_422():
    rng = np.random.default_rng(0)
    for k in range(20):
        data = gzip.compress(rng.bytes(int(rng.integers(1, 4096))))
        assert check_cloud(data, "a.ply.gz") is None


def pcd_lzf_bomb(npts: int, per_point_f8: int) -> bytes:
    """A PCD binary_compressed upload whose LZF stream is back-references of 264 bytes at distance 1: each
    3 input bytes inflate to 264 (88x)."""
    import struct

    usize = npts * (12 + 8 * per_point_f8)
    nref, rem = divmod(usize - 1, 264)
    body = bytes([0, 0]) + bytes([0xE0, 255, 0]) * nref
    if rem:
        body += bytes([(rem - 2) << 5, 0]) if rem - 2 < 7 else bytes([0xE0, rem - 9, 0])
    hdr = (f"VERSION 0.7\nFIELDS x y z f\nSIZE 4 4 4 8\nTYPE F F F F\nCOUNT 1 1 1 {per_point_f8}\nWIDTH {npts}\n"
           f"HEIGHT 1\nPOINTS {npts}\nDATA binary_compressed\n").encode()
    return hdr + struct.pack("<II", len(body), usize) + body


def test_pcd_binary_compressed_honours_the_decompression_limit():
    data = pcd_lzf_bomb(npts=100, per_point_f8=65536)                     # 0.6 MB -> 52 MB
    assert len(data) < 2**20
    with pytest.raises(TooLarge):
        parse_cloud(data, "a.pcd", max_decompressed_bytes=8 * 2**20)


def test_npy_with_a_dimension_numpy_cannot_index_is_a_clear_error(monkeypatch):
    """Found by bench/reliability.py (atheris, npy target): the shape (0, 2**170) escaped to the safety net."""
    from service.pipeline import parse as parse_mod
    monkeypatch.setattr(parse_mod, "_SAFETY_NET", False)
    body = b"{'descr': '<i2', 'fortran_order': False, 'shape': (0, " + b"2" * 53 + b"), }"
    head = b"\x93NUMPY\x01\x00" + len(body + b"\n").to_bytes(2, "little") + body + b"\n"
    with pytest.raises(BadInput, match="cannot index"):
        parse_cloud(head + b"\x00" * 64, "a.npy")
