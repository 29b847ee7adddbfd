"""Cloud colours (NumPy tier): PLY colour properties read into [0, 1] next to the points, and
``prepare_cloud`` averaging them over the same voxels as the points into each patch's neighbour colours.
The colour model's graphs and HTTP route are in tests/export/test_parity_i2c_color.py (they need torch)."""
from __future__ import annotations

import numpy as np
import pytest

from service.errors import BadInput
from service.pipeline.parse import parse_cloud, parse_cloud_colors
from service.pipeline.preprocess import prepare_cloud


def ply(points: np.ndarray, colors: np.ndarray | None = None, kind: str = "uchar", names=("red", "green", "blue"),
        ascii: bool = False) -> bytes:
    """A PLY of float x, y, z and (optionally) three colour properties of PLY type ``kind``."""
    code = {"uchar": "u1", "ushort": "<u2", "float": "<f4", "double": "<f8"}[kind]
    props = ["float x", "float y", "float z"] + ([f"{kind} {n}" for n in names] if colors is not None else [])
    fmt = "ascii" if ascii else "binary_little_endian"
    head = (f"ply\nformat {fmt} 1.0\nelement vertex {len(points)}\n" + "".join(f"property {p}\n" for p in props)
            + "end_header\n").encode()
    if ascii:
        rows = [" ".join(str(v) for v in list(p) + ([] if colors is None else list(c)))
                for p, c in zip(points, points if colors is None else colors)]
        return head + ("\n".join(rows) + "\n").encode()
    if colors is None:
        return head + points.astype("<f4").tobytes()
    rec = np.zeros(len(points), np.dtype([("xyz", "<f4", 3), ("rgb", code, 3)]))
    rec["xyz"], rec["rgb"] = points, colors
    return head + rec.tobytes()


@pytest.fixture(scope="module")
def pts() -> np.ndarray:
    return np.random.default_rng(0).uniform(-1, 1, (50, 3)).astype(np.float32)


@pytest.mark.parametrize("ascii_", [False, True])
def test_uchar_colours_come_back_in_unit_range_beside_their_points(pts, ascii_) -> None:
    rgb = np.random.default_rng(1).integers(0, 256, (50, 3)).astype(np.uint8)
    xyz, col = parse_cloud_colors(ply(pts, rgb, ascii=ascii_), "c.ply")
    np.testing.assert_allclose(xyz, pts, atol=1e-6)
    np.testing.assert_allclose(col * 255.0, rgb, atol=1e-9)
    np.testing.assert_array_equal(parse_cloud(ply(pts, rgb, ascii=ascii_), "c.ply"), xyz)   # colours change nothing


def test_other_types_and_aliases(pts) -> None:
    rgb16 = np.random.default_rng(2).integers(0, 65536, (50, 3)).astype(np.uint16)
    np.testing.assert_allclose(parse_cloud_colors(ply(pts, rgb16, "ushort"), "c.ply")[1] * 65535.0, rgb16, atol=1e-6)
    unit = np.random.default_rng(3).uniform(0, 1, (50, 3)).astype(np.float32)
    np.testing.assert_allclose(parse_cloud_colors(ply(pts, unit, "float"), "c.ply")[1], unit, atol=1e-6)
    byte_scale = unit * 255.0                                              # float colours written as 0-255
    np.testing.assert_allclose(parse_cloud_colors(ply(pts, byte_scale, "float"), "c.ply")[1], unit, atol=1e-5)
    rgb = (unit * 255).astype(np.uint8)
    for names in (("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"), ("Red", "Green", "Blue")):
        np.testing.assert_allclose(parse_cloud_colors(ply(pts, rgb, names=names), "c.ply")[1] * 255.0, rgb)


def test_no_colours_is_none_not_an_error(pts) -> None:
    assert parse_cloud_colors(ply(pts), "c.ply")[1] is None
    assert parse_cloud_colors(ply(pts, np.zeros((50, 3), np.uint8), names=("red", "green", "alpha")), "c.ply")[1] is None
    text = "\n".join(" ".join(map(str, p)) for p in pts).encode()
    xyz, col = parse_cloud_colors(text, "c.xyz")
    assert col is None and xyz.shape == (50, 3)
    assert parse_cloud_colors(ply(pts, np.zeros((50, 3), np.uint8)), "c.ply", colors=False)[1] is None


def test_non_finite_float_colours_are_a_clear_4xx(pts) -> None:
    bad = np.full((50, 3), 0.5, np.float32)
    bad[7, 1] = np.nan
    with pytest.raises(BadInput, match="colours hold NaN"):
        parse_cloud_colors(ply(pts, bad, "float"), "c.ply")
    parse_cloud(ply(pts, bad, "float"), "c.ply")                          # the points alone are fine


PRE = {"voxel_size": 0.025, "feature_voxel": 0.05, "coarse_voxel": 0.125, "max_superpoints": 128, "normal_k": 16,
       "patch_k": 32, "patch_radius": 0.3, "match_radius": 0.075, "features": "ppf"}


def _room(n: int = 20000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1.5, 1.5, (n, 3))
    p[: n // 2, 2] = -1.0                                                  # a floor and a wall, so normals exist
    p[n // 2:, 0] = 1.5
    return p


def test_prepare_cloud_colours_follow_the_voxels_and_leave_the_geometry_alone() -> None:
    p = _room()
    plain = prepare_cloud(p, PRE)
    assert plain.patch_colors is None
    grey = prepare_cloud(p, PRE, np.full((len(p), 3), 0.25))
    np.testing.assert_array_equal(grey.patch_feats, plain.patch_feats)
    np.testing.assert_array_equal(grey.points_c, plain.points_c)
    assert grey.patch_colors.shape == (len(plain.points_c), PRE["patch_k"], 3)
    np.testing.assert_allclose(grey.patch_colors, 0.25, atol=1e-6)
    # colour by height: each neighbour's colour is the mean over its voxels, so it tracks the neighbour's z
    col = np.repeat(((p[:, 2:3] + 1.5) / 3.0), 3, axis=1)
    ci = prepare_cloud(p, PRE, col)
    assert 0.0 <= ci.patch_colors.min() and ci.patch_colors.max() <= 1.0
    floor = ci.points_c[:, 2] < -0.9
    assert np.allclose(ci.patch_colors[floor].mean(), (-1.0 + 1.5) / 3.0, atol=0.1)


def test_prepare_cloud_refuses_colours_of_the_wrong_shape() -> None:
    p = _room(2000)
    with pytest.raises(ValueError, match="colors must be"):
        prepare_cloud(p, PRE, np.zeros((len(p) - 1, 3)))
