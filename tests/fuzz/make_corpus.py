"""Write the committed seed corpus, tests/fuzz/corpus/<target>/ (small: a few files of < 4 KiB per target).

    python -m tests.fuzz.make_corpus        # rewrites the folders; deterministic

Seeds are valid files of each variant (so that the fuzzer starts past the magic bytes and headers) plus a few
known-tricky ones (huge declared counts, truncated bodies, pickled NPY, nested gzip, NaN rows).
"""
from __future__ import annotations

import gzip
import json
import shutil
from pathlib import Path

import numpy as np

from tests.property import formats as F

CORPUS = Path(__file__).resolve().parent / "corpus"


def _rgb_ply(points: np.ndarray, ascii_: bool) -> bytes:
    """A PLY of float x, y, z and uchar red, green, blue (the colour path of ``parse_cloud_colors``)."""
    rgb = (np.arange(len(points) * 3).reshape(-1, 3) * 7 % 256).astype(np.uint8)
    head = (f"ply\nformat {'ascii' if ascii_ else 'binary_little_endian'} 1.0\nelement vertex {len(points)}\n"
            "property float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\n"
            "property uchar blue\nend_header\n").encode()
    if ascii_:
        return head + "".join(f"{x} {y} {z} {r} {g} {b}\n" for (x, y, z), (r, g, b) in zip(points, rgb)).encode()
    rec = np.zeros(len(points), np.dtype([("xyz", "<f4", 3), ("rgb", "u1", 3)]))
    rec["xyz"], rec["rgb"] = points, rgb
    return head + rec.tobytes()


def seeds() -> dict[str, dict[str, bytes]]:
    rng = np.random.default_rng(7)
    pts = np.round(rng.normal(0, 2, (12, 3)), 3)
    p32 = pts.astype(np.float32).astype(np.float64)
    out: dict[str, dict[str, bytes]] = {}
    out["ply"] = {
        "ascii.ply": F.ply_bytes(pts, "ascii", "f8"),
        "ble-f4.ply": F.ply_bytes(p32),
        "bbe-f8-extra.ply": F.ply_bytes(pts, "binary_big_endian", "f8", extra_props=2),
        "face-first.ply": F.ply_bytes(p32, face=True),
        "ascii-face.ply": F.ply_bytes(pts[:4], "ascii", "f4", face=True),
        "huge-count.ply": F.ply_bytes(p32[:3], count=10**12),
        "truncated.ply": F.ply_bytes(p32)[:-7],
        "int16.ply": F.ply_bytes(np.round(pts * 100), "binary_little_endian", "i2"),
        "rgb.ply": _rgb_ply(p32, False),
        "ascii-rgb.ply": _rgb_ply(pts[:5], True),
    }
    out["pcd"] = {
        "ascii.pcd": F.pcd_bytes(pts, "ascii"),
        "binary.pcd": F.pcd_bytes(p32, "binary"),
        "compressed.pcd": F.pcd_bytes(p32, "binary_compressed"),
        "organized.pcd": F.pcd_bytes(np.vstack([p32, [[np.nan] * 3] * 2]), "binary", organized=True),
        "f8.pcd": F.pcd_bytes(pts, "binary", "f8"),
        "huge-count.pcd": F.pcd_bytes(p32[:3], count=2**40),
        "truncated.pcd": F.pcd_bytes(p32, "binary_compressed")[:-5],
    }
    out["text"] = {
        "plain.xyz": F.text_bytes(pts),
        "header.xyz": F.text_bytes(pts, " ", "x y z"),
        "pts-count.xyz": F.text_bytes(pts, " ", None, True),
        "crlf-bom.xyz": b"\xef\xbb\xbf" + F.text_bytes(pts).replace(b"\n", b"\r\n"),
        "comments.xyz": b"# scan\n// tool\n" + F.text_bytes(pts[:4]) + b"\n\n# end\n",
        "nan.xyz": F.text_bytes(np.vstack([pts[:3], [[np.nan, 0, 0]]])),
        "six-cols.xyz": F.text_bytes(np.hstack([pts, pts])),
    }
    out["csv"] = {
        "plain.csv": F.text_bytes(pts, ","),
        "header.csv": F.text_bytes(pts, ",", "X,Y,Z"),
        "semicolon.csv": F.text_bytes(pts, ";"),
        "ragged.csv": F.text_bytes(pts[:4], ",") + b"1,2\n",
    }
    out["npy"] = {
        "f8.npy": F.npy_bytes(pts),
        "f4-fortran.npy": F.npy_bytes(np.asfortranarray(p32.astype(np.float32))),
        "structured.npy": F.npy_bytes(np.array([tuple(r) for r in p32], dtype=[("x", "<f4"), ("y", "<f4"),
                                                                                ("z", "<f4")])),
        "i2-4cols.npy": F.npy_bytes(np.zeros((5, 4), dtype="<i2")),
        "pickle.npy": F.npy_bytes(np.array([1, "a", None], dtype=object), allow_pickle=True),
        "v2.npy": b"\x93NUMPY\x02\x00" + (0x76).to_bytes(4, "little") +
                  b"{'descr': '<f8', 'fortran_order': False, 'shape': (2, 3), }".ljust(0x75) + b"\n" + bytes(48),
    }
    out["npz"] = {
        "points.npz": F.npz_bytes({"points": pts}),
        "stored.npz": F.npz_bytes({"xyz": p32, "colors": np.zeros((12, 3), "u1")}, compressed=False),
        "single.npz": F.npz_bytes({"arr_0": pts}),
        "ambiguous.npz": F.npz_bytes({"a": pts, "b": pts}),
        "no-npy.npz": F.zip_with("readme.txt", b"hello"),
    }
    try:
        out["las"] = {
            "v12-pf0.las": F.las_bytes(pts, "1.2", 0),
            "v12-pf3.las": F.las_bytes(pts[:4], "1.2", 3),
            "v14-pf6.las": F.las_bytes(pts[:4], "1.4", 6),
            "v12-pf1.laz": F.las_bytes(pts[:6], "1.2", 1, compressed=True),
            "v14-pf6.laz": F.las_bytes(pts[:6], "1.4", 6, compressed=True),
        }
    except ImportError:
        out["las"] = {"header-only.las": b"LASF" + bytes(400)}
    out["gzip"] = {
        "ply.gz": F.gzip_bytes(F.ply_bytes(p32)),
        "xyz.gz": F.gzip_bytes(F.text_bytes(pts)),
        "pcd.gz": F.gzip_bytes(F.pcd_bytes(p32, "binary_compressed")),
        "two-members.gz": F.gzip_bytes(F.text_bytes(pts[:6])) + F.gzip_bytes(F.text_bytes(pts[6:])),
        "nested.gz": F.gzip_bytes(F.gzip_bytes(F.text_bytes(pts))),
        "truncated.gz": F.gzip_bytes(F.ply_bytes(p32))[:-9],
        "zeros.gz": gzip.compress(b"\0" * 60000, 9, mtime=0),
    }
    # gzip / npz targets: first byte 0 = the file as is, 1 = content that the target wraps itself
    out["gzip"] = {k: b"\0" + v for k, v in out["gzip"].items()}
    out["gzip"] |= {"wrap-ply": b"\1" + F.ply_bytes(p32), "wrap-pcd": b"\1" + F.pcd_bytes(p32, "binary"),
                    "wrap-xyz": b"\1" + F.text_bytes(pts[:5])}
    out["npz"] = {k: b"\0" + v for k, v in out["npz"].items()}
    out["npz"] |= {"wrap-f8.npy": b"\1" + F.npy_bytes(pts), "wrap-structured.npy": b"\1" + out["npy"]["structured.npy"],
                   "wrap-pickle.npy": b"\1" + out["npy"]["pickle.npy"]}
    out["sniff"] = {k: v for k, v in [*out["ply"].items(), *out["pcd"].items(), *out["text"].items(),
                                      *out["npy"].items()] if len(v) < 1500 and "huge" not in k}
    out["json"] = {
        "points.json": json.dumps(pts.tolist()).encode(),
        "ints.json": b"[[1, 2, 3], [4, 5, 6], [7, 8, 9]]",
        "bad-row.json": b"[[1, 2, 3], [4, 5], [7, 8, 9]]",
        "types.json": b'[[1, 2, 3], [true, null, "x"], {"a": 1}]',
        "big.json": b"[[1e308, 1e308, 1e308], [2e308, 0, 0], [" + b"9" * 400 + b", 0, 0]]",
        "nan.json": b"[[NaN, 0, 0], [Infinity, 0, 0], [0, 0, 0]]",
    }
    return out


def main() -> None:
    for target, files in seeds().items():
        d = CORPUS / target
        shutil.rmtree(d, ignore_errors=True)
        d.mkdir(parents=True)
        for name, data in files.items():
            assert len(data) < 8192, (target, name, len(data))
            (d / name).write_bytes(data)
    total = sum(p.stat().st_size for p in CORPUS.rglob("*") if p.is_file())
    print(f"wrote {sum(1 for p in CORPUS.rglob('*') if p.is_file())} files, {total} bytes, under {CORPUS}")


if __name__ == "__main__":
    main()
