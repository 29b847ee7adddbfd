"""Writers of small valid point-cloud files (test side, NumPy + struct only) and hypothesis strategies that
build structured-but-corrupt inputs from them.  Shared by the property tests, the fuzz targets' corpus
generator (tests/fuzz/make_corpus.py) and bench/reliability.py."""
from __future__ import annotations

import gzip
import io
import struct
import zipfile

import numpy as np
from hypothesis import strategies as st

PLY_TYPES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
             "f4": "float", "f8": "double"}
PCD_TYPES = {"i1": ("I", 1), "u1": ("U", 1), "i2": ("I", 2), "u2": ("U", 2), "i4": ("I", 4), "u4": ("U", 4),
             "f4": ("F", 4), "f8": ("F", 8)}
HUGE_COUNTS = (10**7, 2**31, 2**32 + 3, 2**63 - 1, 10**30)


# ------------------------------------------------------------------------------------------------------------
# writers
# ------------------------------------------------------------------------------------------------------------


def ply_bytes(points: np.ndarray, fmt: str = "binary_little_endian", code: str = "f4", count: int | None = None,
              extra_props: int = 0, face: bool = False) -> bytes:
    """A PLY file; ``count`` overrides the declared vertex count (the body keeps len(points) rows)."""
    n = len(points) if count is None else count
    head = ["ply", f"format {fmt} 1.0", "comment made by tests/property/formats.py"]
    if face:
        head += ["element face 1", "property list uchar int vertex_indices"]
    head += [f"element vertex {n}"] + [f"property {PLY_TYPES[code]} {a}" for a in "xyz"]
    head += [f"property uchar extra{k}" for k in range(extra_props)]
    head.append("end_header")
    out = ("\n".join(head) + "\n").encode()
    cols = [points[:, j] for j in range(3)] + [np.zeros(len(points))] * extra_props
    if fmt == "ascii":
        if face:
            out += b"3 0 1 2\n"
        rows = np.stack(cols, 1) if len(points) else np.zeros((0, 3 + extra_props))
        return out + "".join(" ".join(repr(float(v)) for v in r) + "\n" for r in rows).encode()
    e = "<" if fmt == "binary_little_endian" else ">"
    if face:
        out += struct.pack(e + "B3i", 3, 0, 1, 2)
    dt = np.dtype([(a, e + code) for a in "xyz"] + [(f"extra{k}", "u1") for k in range(extra_props)])
    rec = np.zeros(len(points), dtype=dt)
    for j, a in enumerate("xyz"):
        rec[a] = points[:, j]
    return out + rec.tobytes()


def lzf_literals(raw: bytes) -> bytes:
    """A valid LZF stream made of literal runs only (liblzf control bytes 0..31)."""
    out = bytearray()
    for i in range(0, len(raw), 32):
        chunk = raw[i:i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def pcd_bytes(points: np.ndarray, data: str = "binary", code: str = "f4", count: int | None = None,
              organized: bool = False) -> bytes:
    n = len(points) if count is None else count
    t, size = PCD_TYPES[code]
    w, h = (n, 1) if not organized or n % 2 else (n // 2, 2)
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE {size} {size} {size}\nTYPE {t} {t} {t}\n"
            f"COUNT 1 1 1\nWIDTH {w}\nHEIGHT {h}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n").encode()
    arr = points.astype("<" + code)
    if data == "ascii":
        return head + "".join(" ".join(repr(float(v)) for v in r) + "\n" for r in arr).encode()
    if data == "binary":
        return head + arr.tobytes()
    soa = np.ascontiguousarray(arr.T).tobytes()                             # field by field
    comp = lzf_literals(soa)
    return head + struct.pack("<II", len(comp), len(soa)) + comp


def text_bytes(points: np.ndarray, delim: str = " ", header: str | None = None, count_line: bool = False) -> bytes:
    lines = [header] if header else []
    if count_line:
        lines.append(str(len(points)))
    lines += [delim.join(repr(float(v)) for v in r) for r in points]
    return ("\n".join(lines) + "\n").encode()


def npy_bytes(arr: np.ndarray, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=allow_pickle)
    return buf.getvalue()


def npy_header(shape: str, descr: str = "'<f8'", version: int = 1) -> bytes:
    """A hand-made NPY header (any shape text, e.g. '(10**12, 3)'), without data."""
    hdr = f"{{'descr': {descr}, 'fortran_order': False, 'shape': {shape}, }}".encode()
    pre = 10 if version == 1 else 12
    hdr += b" " * (-(len(hdr) + 1 + pre) % 64) + b"\n"
    ln = struct.pack("<H" if version == 1 else "<I", len(hdr))
    return b"\x93NUMPY" + bytes([version, 0]) + ln + hdr


def npz_bytes(arrays: dict[str, np.ndarray], compressed: bool = True) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return buf.getvalue()


def las_bytes(points: np.ndarray, version: str = "1.2", point_format: int = 0, compressed: bool = False) -> bytes:
    """A LAS / LAZ file written by laspy (needs laspy; LAZ needs lazrs)."""
    import laspy

    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.zeros(3)
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    buf = io.BytesIO()
    las.write(buf, do_compress=compressed, laz_backend=laspy.LazBackend.Lazrs if compressed else None)
    return buf.getvalue()


def gzip_bytes(data: bytes) -> bytes:
    return gzip.compress(data, compresslevel=1, mtime=0)


def gzip_bomb(expanded: int, member: int = 16 * 1024 * 1024) -> bytes:
    """gzip members of zeros, concatenated, that inflate to ``expanded`` bytes (about 1/1000 of it on the wire)."""
    one = gzip.compress(b"\0" * member, compresslevel=9, mtime=0)
    return one * max(1, -(-expanded // member))


def zip_with(name: str, payload: bytes) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(zipfile.ZipInfo(name, date_time=(2020, 1, 1, 0, 0, 0)), payload, zipfile.ZIP_DEFLATED)
    return buf.getvalue()


# ------------------------------------------------------------------------------------------------------------
# strategies
# ------------------------------------------------------------------------------------------------------------

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False, width=32)
any_float = st.one_of(finite, st.just(float("nan")), st.just(float("inf")), st.just(-float("inf")), st.floats())


@st.composite
def point_arrays(draw, min_n: int = 0, max_n: int = 40, elements=finite) -> np.ndarray:
    n = draw(st.integers(min_n, max_n))
    vals = draw(st.lists(elements, min_size=3 * n, max_size=3 * n))
    return np.asarray(vals, dtype=np.float64).reshape(n, 3)


@st.composite
def mutated(draw, base: bytes) -> bytes:
    """``base`` truncated, with a few bytes overwritten / inserted / deleted, or extended with junk."""
    data = bytearray(base)
    for _ in range(draw(st.integers(0, 4))):
        op = draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate", "append", "splice_int"]))
        if not data and op not in ("insert", "append"):
            continue
        pos = draw(st.integers(0, max(0, len(data) - 1)))
        if op == "flip":
            data[pos] ^= 1 << draw(st.integers(0, 7))
        elif op == "set":
            data[pos] = draw(st.sampled_from([0, 1, 0x7F, 0x80, 0xFF, ord("\n"), ord(" "), ord("-"), ord("9")]))
        elif op == "insert":
            data[pos:pos] = draw(st.binary(max_size=16))
        elif op == "delete":
            del data[pos:pos + draw(st.integers(1, 16))]
        elif op == "truncate":
            del data[pos:]
        elif op == "append":
            data += draw(st.binary(max_size=64))
        else:                                                               # a 4- or 8-byte extreme integer
            fmt = draw(st.sampled_from(["<I", "<i", "<Q", "<q", "<d", "<f", ">I"]))
            val = draw(st.sampled_from([0, 1, -1, 2**31 - 1, 2**32 - 1, 2**63 - 1, -2**63]))
            try:
                packed = struct.pack(fmt, val)
            except struct.error:
                packed = struct.pack(fmt, 0)
            data[pos:pos + len(packed)] = packed
    return bytes(data)


@st.composite
def ply_files(draw) -> bytes:
    pts = draw(point_arrays())
    fmt = draw(st.sampled_from(["ascii", "binary_little_endian", "binary_big_endian"]))
    code = draw(st.sampled_from(sorted(PLY_TYPES)))
    count = draw(st.one_of(st.none(), st.integers(0, 64), st.sampled_from(HUGE_COUNTS)))
    base = ply_bytes(pts, fmt, code, count, draw(st.integers(0, 2)), draw(st.booleans()))
    if draw(st.booleans()):                                                 # valid header, random body
        head = base[: base.index(b"end_header\n") + len(b"end_header\n")]
        return head + draw(st.binary(max_size=512))
    return draw(mutated(base))


@st.composite
def pcd_files(draw) -> bytes:
    pts = draw(point_arrays())
    data = draw(st.sampled_from(["ascii", "binary", "binary_compressed"]))
    code = draw(st.sampled_from(sorted(PCD_TYPES)))
    count = draw(st.one_of(st.none(), st.integers(0, 64), st.sampled_from(HUGE_COUNTS)))
    base = pcd_bytes(pts, data, code, count, draw(st.booleans()))
    if draw(st.booleans()):
        head = base[: base.index(b"DATA ") + base[base.index(b"DATA "):].index(b"\n") + 1]
        body = draw(st.binary(max_size=512))
        if data == "binary_compressed" and draw(st.booleans()):            # plausible size header, junk stream
            body = struct.pack("<II", len(body), draw(st.integers(0, 2**32 - 1))) + body
        return head + body
    return draw(mutated(base))


@st.composite
def text_files(draw) -> bytes:
    pts = draw(point_arrays(elements=any_float if draw(st.integers(0, 3)) == 0 else finite))
    base = text_bytes(pts, draw(st.sampled_from([" ", ",", ";", "\t", "  "])),
                      draw(st.sampled_from([None, "x y z", "X,Y,Z", "# comment", "//x y z"])), draw(st.booleans()))
    if draw(st.booleans()):
        base = draw(st.sampled_from([b"\xef\xbb\xbf", b"", b"\r\n"])) + base.replace(b"\n", draw(st.sampled_from(
            [b"\n", b"\r\n", b"\r"])))
    return draw(mutated(base))


@st.composite
def npy_files(draw) -> bytes:
    kind = draw(st.sampled_from(["plain", "dtype", "structured", "object", "fortran", "shape", "header"]))
    pts = draw(point_arrays())
    if kind == "plain":
        base = npy_bytes(pts)
    elif kind == "dtype":
        dt = draw(st.sampled_from(["<f4", ">f8", "<i2", "<u8", "<f2", "<c16", "|b1", "<M8[s]", "<U3", "|V8"]))
        cols = draw(st.integers(0, 5))
        base = npy_bytes(np.zeros((len(pts), cols), dtype=dt))
    elif kind == "structured":
        rec = np.zeros(len(pts), dtype=[("x", "<f4"), ("Y", "<f8"), ("z", "<i4"), ("w", "u1")])
        base = npy_bytes(rec)
    elif kind == "object":
        base = npy_bytes(np.array([[1, "a", None]] * 3, dtype=object), allow_pickle=True)
    elif kind == "fortran":
        base = npy_bytes(np.asfortranarray(pts))
    elif kind == "shape":
        shape = tuple(draw(st.lists(st.integers(0, 5), min_size=0, max_size=4)))
        base = npy_bytes(np.zeros(shape))
    else:                                                                    # a hand-made header dict
        shape = draw(st.sampled_from(["(3,)", "(10, 3)", "(-1, 3)", "(99999999999, 3)", "(2**40, 3)", "()",
                                      "(1, 1, 5, 3)", "'abc'", "(3, 10**18)"]))
        descr = draw(st.sampled_from(["'<f8'", "'|O'", "[('x','<f4'),('y','<f4'),('z','<f4')]", "'bogus'", "42"]))
        hdr = f"{{'descr': {descr}, 'fortran_order': {draw(st.sampled_from(['False', 'True', '1']))}, " \
              f"'shape': {shape}, }}".encode()
        hdr += b" " * (-(len(hdr) + 11) % 64) + b"\n"
        ver = draw(st.sampled_from([b"\x01\x00", b"\x02\x00", b"\x03\x00", b"\x09\x09"]))
        lenfmt = "<H" if ver == b"\x01\x00" else "<I"
        base = b"\x93NUMPY" + ver + struct.pack(lenfmt, len(hdr)) + hdr + draw(st.binary(max_size=256))
        return base
    return draw(mutated(base))


@st.composite
def npz_files(draw) -> bytes:
    pts = draw(point_arrays())
    names = draw(st.lists(st.sampled_from(["points", "xyz", "a", "b", "colors"]), min_size=0, max_size=3,
                          unique=True))
    if not names and draw(st.booleans()):
        return draw(mutated(zip_with("readme.txt", b"hello")))
    if draw(st.booleans()):
        return draw(mutated(zip_with("points.npy", draw(npy_files()))))
    base = npz_bytes({n: pts for n in names}, draw(st.booleans()))
    return draw(mutated(base))


@st.composite
def las_files(draw) -> bytes:
    pts = draw(point_arrays(max_n=20, elements=st.floats(-1000, 1000, allow_nan=False, width=32)))
    version, pf = draw(st.sampled_from([("1.2", 0), ("1.2", 1), ("1.2", 3), ("1.4", 6), ("1.4", 7)]))
    compressed = draw(st.booleans())
    try:
        base = las_bytes(pts, version, pf, compressed)
    except ImportError:
        base = b"LASF" + bytes(400)
    return draw(mutated(base))


@st.composite
def gzip_files(draw) -> bytes:
    inner = draw(st.one_of(st.binary(max_size=256), ply_files(), text_files(), pcd_files()))
    gz = gzip_bytes(inner)
    how = draw(st.sampled_from(["plain", "mutated", "truncated", "concat", "nested", "trailing", "random"]))
    if how == "mutated":
        return draw(mutated(gz))
    if how == "truncated":
        return gz[: draw(st.integers(2, max(2, len(gz) - 1)))]
    if how == "concat":
        return gz + gzip_bytes(draw(st.binary(max_size=64)))
    if how == "nested":
        return gzip_bytes(gz)
    if how == "trailing":
        return gz + draw(st.binary(max_size=32))
    if how == "random":
        return b"\x1f\x8b" + draw(st.binary(max_size=256))
    return gz


structured_files = st.one_of(ply_files(), pcd_files(), text_files(), npy_files(), npz_files(), las_files(),
                             gzip_files())
