"""service.render (PNG of a registration), POST /register.png and the viewer page's static files."""
from __future__ import annotations

import io
import json

import numpy as np
import pytest

from service import render
from tests.conftest import make_client, random_rigid

matplotlib_image = pytest.importorskip("matplotlib.image")
ORANGE, BLUE = (np.array([int(render.SOURCE_COLOR[i:i + 2], 16) for i in (1, 3, 5)]) / 255.0,
                np.array([int(render.TARGET_COLOR[i:i + 2], 16) for i in (1, 3, 5)]) / 255.0)


def decode(png: bytes) -> np.ndarray:
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    return matplotlib_image.imread(io.BytesIO(png), format="png")[..., :3]


def colours(img: np.ndarray) -> tuple[int, int, int]:
    """(non-white pixels, source-orange-ish pixels, target-blue-ish pixels)."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    non_bg = int((img.min(-1) < 0.9).sum())
    orange = int(((r > 0.8) & (g > 0.35) & (g < 0.75) & (b < 0.45)).sum())
    blue = int(((b > 0.5) & (r < 0.45) & (b - r > 0.25)).sum())
    return non_bg, orange, blue


def ply_bytes(points: np.ndarray) -> bytes:
    head = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(points)}\nproperty float x\n" \
           "property float y\nproperty float z\nend_header\n"
    return head.encode() + points.astype("<f4").tobytes()


def is_problem(r, status: int) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["status"] == status and {"type", "title", "detail", "request_id"} <= set(body)
    return body


@pytest.fixture(scope="module")
def clouds(golden_dir):
    case = np.load(golden_dir / "case_000.npz")
    return case["src"], case["ref"]


@pytest.fixture(scope="module")
def client(golden_dir):
    yield from make_client(golden_dir, min_points=10)


# ------------------------------------------------------------------------------------------------ render_png

def test_render_png_is_a_png_with_both_clouds(rng):
    tgt = rng.uniform(-1, 1, (5000, 3)) * [2.0, 1.0, 0.2]
    t = random_rigid(rng, 0.5)
    src = (tgt[:2500] - t[:3, 3]) @ t[:3, :3]      # t maps src onto half of tgt
    png = render.render_png(src, tgt, t)
    img = decode(png)
    assert img.shape == (600, 800, 3)
    non_bg, orange, blue = colours(img)
    assert non_bg > 0.02 * img.shape[0] * img.shape[1]
    assert orange > 500 and blue > 500, (orange, blue)
    # both panels are drawn: each half holds both colours
    for half in (img[:, :400], img[:, 400:]):
        assert min(colours(half)[1:]) > 200
    assert render.render_png(src, tgt, t) == png, "not deterministic"
    assert decode(render.render_png(src, tgt, t, width=320, height=240)).shape == (240, 320, 3)


def test_render_png_thins_large_clouds_deterministically(rng):
    big = rng.standard_normal((120_000, 3))
    assert len(render.thin(big)) <= render.MAX_POINTS
    assert np.array_equal(render.thin(big), big[::6])
    png = render.render_png(big, big + 0.1, np.eye(4))
    assert png == render.render_png(big, big + 0.1, np.eye(4))


@pytest.mark.parametrize("src, tgt, t, needle", [
    (np.zeros((10, 2)), np.zeros((10, 3)), np.eye(4), "source"),
    (np.zeros((10, 3)), np.zeros((0, 3)), np.eye(4), "target"),
    (np.zeros((10, 3)), np.zeros((10, 3)), np.eye(3), "transformation"),
    (np.full((10, 3), np.nan), np.zeros((10, 3)), np.eye(4), "non-finite"),
])
def test_render_png_rejects_bad_arrays(src, tgt, t, needle):
    with pytest.raises(ValueError, match=needle):
        render.render_png(src, tgt, t)


# ------------------------------------------------------------------------------------------------ /register.png

def test_register_png_multipart(client, clouds):
    src, ref = clouds
    files = {"source": ("s.ply", ply_bytes(src)), "target": ("t.ply", ply_bytes(ref))}
    r = client.post("/register.png", files=files, data={"num_steps": "3", "seed": "2"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/png"
    img = decode(r.content)
    assert img.shape == (600, 800, 3)
    non_bg, orange, blue = colours(img)
    assert non_bg > 1000 and orange > 100 and blue > 100, (non_bg, orange, blue)
    t = np.array(json.loads(r.headers["x-transformation"]))
    assert t.shape == (4, 4) and np.allclose(t[3], [0, 0, 0, 1])
    assert 0.0 <= float(r.headers["x-fitness"]) <= 1.0 and 0.0 <= float(r.headers["x-ambiguity"]) <= 1.0
    assert r.headers["x-request-id"]
    # the same registration /register does (same seed, same answer)
    body = client.post("/register", files=files, data={"num_steps": "3", "seed": "2"}).json()
    np.testing.assert_allclose(t, body["transformation"], atol=1e-12)


def test_register_png_json_and_size(client, clouds):
    src, ref = clouds
    r = client.post("/register.png?width=400&height=300",
                    json={"source": src.tolist(), "target": ref.tolist(), "num_steps": 2, "num_hypotheses": 1})
    assert r.status_code == 200, r.text
    assert decode(r.content).shape == (300, 400, 3)


def test_register_png_draws_the_uploaded_clouds_moved_by_the_answer(client, clouds, monkeypatch):
    """The picture is render_png(uploaded source, uploaded target, answer), also when the clouds have to be
    parsed again (service.viewer._clouds_of no longer finds them in the prepared call)."""
    from service import viewer

    src, ref = clouds
    files = {"source": ("s.ply", ply_bytes(src)), "target": ("t.ply", ply_bytes(ref))}
    r = client.post("/register.png", files=files, data={"num_steps": "2"})
    assert r.status_code == 200, r.text
    t = np.array(json.loads(r.headers["x-transformation"]))
    # the service parses the float32 PLY: the same numbers as src.astype(float32)
    expect = render.render_png(src.astype(np.float32).astype(np.float64), ref.astype(np.float32).astype(np.float64), t)
    assert r.content == expect
    monkeypatch.setattr(viewer, "_clouds_of", lambda call: None)
    again = client.post("/register.png", files=files, data={"num_steps": "2"})
    assert again.status_code == 200, again.text
    assert again.content == expect
    js = client.post("/register.png", json={"source": src.tolist(), "target": ref.tolist(), "num_steps": 2})
    assert js.status_code == 200, js.text     # float64 points: the same pose up to float32 rounding
    np.testing.assert_allclose(json.loads(js.headers["x-transformation"]), t, atol=1e-5)


def test_register_png_units_draws_in_metres(client, clouds, monkeypatch):
    """units=cm: the header's translation is in cm (as /register answers), the picture is drawn in metres."""
    from service import viewer
    from service.pipeline.parse import apply_units

    src, ref = (c.astype(np.float64) * 100.0 for c in clouds)
    body = {"source": src.tolist(), "target": ref.tolist(), "units": "cm", "num_steps": 2}
    r = client.post("/register.png", json=body)
    assert r.status_code == 200, r.text
    t_cm = np.array(json.loads(r.headers["x-transformation"]))
    np.testing.assert_allclose(t_cm, client.post("/register", json=body).json()["transformation"], atol=1e-12)
    t_m = t_cm.copy()
    t_m[:3, 3] /= 100.0
    expect = render.render_png(apply_units(src, "cm"), apply_units(ref, "cm"), t_m)
    assert r.content == expect
    monkeypatch.setattr(viewer, "_clouds_of", lambda call: None)       # the fallback converts units too
    assert client.post("/register.png", json=body).content == expect


@pytest.mark.parametrize("kwargs, needle", [
    ({"files": {"source": ("s.xyz", b"1 2 3\n")}}, "target"),
    ({"files": {"source": ("s.xyz", b"not a cloud"), "target": ("t.xyz", b"1 2 3\n")}}, "source"),
    ({"json": {"source": [[0, 0, 0]] * 20, "target": [[0, 0, 0]] * 20, "bogus": 1}}, "bogus"),
    ({"content": b"abc", "headers": {"content-type": "text/plain"}}, "Content-Type"),
])
def test_register_png_bad_input_is_422_problem(client, kwargs, needle):
    body = is_problem(client.post("/register.png", **kwargs), 422)
    assert needle in body["detail"], body


def test_register_png_bad_size_is_422_problem(client, clouds):
    src, ref = clouds
    is_problem(client.post("/register.png?width=5", json={"source": src.tolist(), "target": ref.tolist()}), 422)


def test_register_png_is_documented(client):
    paths = client.get("/openapi.json").json()["paths"]
    assert "image/png" in paths["/register.png"]["post"]["responses"]["200"]["content"]
    assert "/" not in paths   # the page is not part of the API


# ------------------------------------------------------------------------------------------------ the page

def test_index_page_and_static_files(client):
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    for needle in ('id="source-file"', 'id="target-file"', 'id="register"', 'id="transformation"',
                   'id="ambiguity"', 'id="step-slider"', '<canvas id="view"', "static/app.js", '"three":'):
        assert needle in r.text, needle
    assert "https://" not in r.text.replace("https://diffreg.dev", ""), "no CDN"
    for path in ("/static/app.js", "/static/view.js", "/static/clouds.js", "/static/style.css",
                 "/static/vendor/three/three.module.min.js", "/static/vendor/three/OrbitControls.js",
                 "/static/vendor/three/PLYLoader.js", "/static/vendor/three/PCDLoader.js"):
        got = client.get(path)
        assert got.status_code == 200, path
    assert "MIT License" in client.get("/static/vendor/three/LICENSE").text
    assert "javascript" in client.get("/static/app.js").headers["content-type"]
    is_problem(client.get("/static/nope.js"), 404)
    is_problem(client.get("/static/../service/main.py"), 404)
