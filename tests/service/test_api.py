"""Tier 5, HTTP: the app on the golden tiny model, through its lifespan (TestClient)."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from service.errors import ModelContractError
from tests.conftest import make_client


def ply_bytes(points: np.ndarray) -> bytes:
    head = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(points)}\nproperty float x\n" \
           "property float y\nproperty float z\nend_header\n"
    return head.encode() + points.astype("<f4").tobytes()


@pytest.fixture(scope="module")
def clouds(golden_dir):
    case = np.load(golden_dir / "case_000.npz")
    return case["src"], case["ref"]


def is_problem(r, status: int) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert {"type", "title", "status", "detail", "request_id"} <= set(body)
    assert body["status"] == status and body["request_id"] == r.headers["x-request-id"]
    return body


def test_health_ready_models(client, golden_dir):
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json()["status"] == "ready"
    man = json.loads((golden_dir / "manifest.json").read_text())
    m = client.get("/models").json()["models"][0]
    assert m["model_name"] == man["model_name"] and m["git_commit"] == man["git_commit"]
    assert m["graphs"]["denoiser"]["sha256"] == man["graphs"]["denoiser"]["sha256"]


def test_register_multipart(client, clouds):
    src, ref = clouds
    r = client.post("/register", files={"source": ("s.ply", ply_bytes(src)), "target": ("t.ply", ply_bytes(ref))},
                    data={"num_steps": "3", "seed": "2", "return_steps": "true"})
    assert r.status_code == 200, r.text
    body = r.json()
    t = np.array(body["transformation"])
    assert t.shape == (4, 4) and np.allclose(t[3], [0, 0, 0, 1])
    np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-6)
    assert body["num_steps"] == 3 and body["seed"] == 2 and len(body["step_transformations"]) == 3
    assert body["model"]["name"] == "diffreg-pc2pc-tiny" and body["request_id"] == r.headers["x-request-id"]
    assert 0.0 <= body["fitness"] <= 1.0 and body["num_correspondences"] == len(body["correspondences"])
    assert all(isinstance(c[0], int) and isinstance(c[1], int) for c in body["correspondences"])
    assert {"preprocess", "backbone", "denoise", "pose", "total"} <= set(body["timings_ms"])


def test_register_returns_ranked_hypotheses(client, clouds):
    src, ref = clouds
    body = client.post("/register", json={"source": src.tolist(), "target": ref.tolist(), "num_hypotheses": 4,
                                          "num_steps": 2}).json()
    hs = body["hypotheses"]
    assert [h["chain"] for h in hs] != [] and sorted(h["chain"] for h in hs) == [0, 1, 2, 3]
    assert all(a["score"] >= b["score"] for a, b in zip(hs, hs[1:]))
    assert 0.0 <= body["ambiguity"] <= 1.0
    # the answer is the best hypothesis, refined: without ICP they are the same matrix
    raw = client.post("/register", json={"source": src.tolist(), "target": ref.tolist(), "num_hypotheses": 4,
                                         "num_steps": 2, "refine": False}).json()
    np.testing.assert_allclose(raw["transformation"], raw["hypotheses"][0]["transformation"], atol=1e-9)
    one = client.post("/register", json={"source": src.tolist(), "target": ref.tolist(), "num_hypotheses": 1}).json()
    assert len(one["hypotheses"]) == 1 and one["ambiguity"] == 0.0


def test_register_hypotheses_over_server_limit_is_422(client, clouds):
    src, ref = clouds
    body = is_problem(client.post("/register", json={"source": src.tolist(), "target": ref.tolist(),
                                                     "num_hypotheses": 12}), 422)
    assert "num_hypotheses 12 exceeds" in body["detail"]


def test_register_json_equals_multipart(client, clouds):
    src, ref = clouds
    src32, ref32 = src.astype(np.float32).astype(np.float64), ref.astype(np.float32).astype(np.float64)
    a = client.post("/register", json={"source": src32.tolist(), "target": ref32.tolist(), "seed": 4}).json()
    b = client.post("/register", files={"source": ("s.ply", ply_bytes(src)), "target": ("t.ply", ply_bytes(ref))},
                    data={"seed": "4"}).json()
    np.testing.assert_allclose(a["transformation"], b["transformation"], atol=1e-9)


def test_request_id_is_echoed(client, clouds):
    r = client.get("/readyz", headers={"X-Request-ID": "abc-123"})
    assert r.headers["x-request-id"] == "abc-123"
    r = client.get("/readyz", headers={"X-Request-ID": "bad id with spaces"})
    assert r.headers["x-request-id"] != "bad id with spaces"


@pytest.mark.parametrize("files,data,needle", [
    ({"source": ("s.ply", b"ply\nformat ascii 1.0\nelement vertex 5\nend_header\n")}, {}, "target"),
    ({"source": ("s.ply", b"garbage\x00\x01"), "target": ("t.ply", b"garbage")}, {}, "source"),
    ({"source": ("s.xyz", b"1 2 3\n4 5\n"), "target": ("t.xyz", b"1 2 3\n")}, {}, "source"),
    ({"source": ("s.xyz", b"1 2 3\n"), "target": ("t.xyz", b"1 2 3\n")}, {"num_steps": "0"}, "num_steps"),
    ({"source": ("s.xyz", b"1 2 3\n"), "target": ("t.xyz", b"1 2 3\n")}, {"num_steps": "abc"}, "num_steps"),
    ({"source": ("s.xyz", b"1 2 3\n"), "target": ("t.xyz", b"1 2 3\n")}, {"colour": "red"}, "unknown"),
    ({"source": ("s.xyz", b"1 2 3\n"), "target": ("t.xyz", b"1 2 3\n"), "extra": ("e.xyz", b"1 2 3\n")}, {}, "extra"),
])
def test_register_bad_multipart_is_422(client, files, data, needle):
    body = is_problem(client.post("/register", files=files, data=data), 422)
    assert needle in body["detail"], body["detail"]


def test_register_too_few_points_is_422(client):
    pts = "\n".join("0 0 0" for _ in range(5)).encode()
    body = is_problem(client.post("/register", files={"source": ("s.xyz", pts), "target": ("t.xyz", pts)}), 422)
    assert "point" in body["detail"]


def test_register_nan_is_422(client, clouds):
    src, ref = clouds
    bad = src.copy()
    bad[3, 1] = np.nan
    is_problem(client.post("/register", files={"source": ("s.ply", ply_bytes(bad)), "target": ("t.ply", ply_bytes(ref))}), 422)


def test_register_tiny_extent_is_422(client):
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 0.05, (500, 3))                                   # 5 cm across: millimetres given as metres?
    body = is_problem(client.post("/register", json={"source": pts.tolist(), "target": pts.tolist()}), 422)
    assert "superpoints" in body["detail"]


@pytest.mark.parametrize("payload,needle", [
    (b"{not json", "JSON"),
    (b"[1, 2, 3]", "object"),
    (json.dumps({"source": [[0, 0, 0]] * 20}).encode(), "target"),
    (json.dumps({"source": [[0, 0]] * 20, "target": [[0, 0, 0]] * 20}).encode(), "source"),
    (json.dumps({"source": [[0, 0, 0]] * 20, "target": [[0, 0, 0]] * 20, "bogus": 1}).encode(), "unknown field"),
    (json.dumps({"source": "abc", "target": [[0, 0, 0]] * 20}).encode(), "source"),
    (json.dumps({"source": [[0, 0, 0]] * 20, "target": [[0, 0, 0]] * 20, "seed": -1}).encode(), "seed"),
    (json.dumps({"source": [[0, 0, 0]] * 20, "target": [[0, 0, 0]] * 20, "num_hypotheses": 0}).encode(), "num_hypotheses"),
    (json.dumps({"source": [[0, 0, 0]] * 20, "target": [[0, 0, 0]] * 20, "num_hypotheses": 99}).encode(), "num_hypotheses"),
    (json.dumps({"source": [[0, 0, 0]] * 20, "target": [[0, 0, 0]] * 20, "num_steps": True}).encode(), "not a boolean"),
    (json.dumps({"source": [[0, 0, 0]] * 20, "target": [[0, 0, 0]] * 20, "seed": False}).encode(), "not a boolean"),
    (json.dumps({"source": [[0, 0, 0]] * 20, "target": [[0, 0, 0]] * 20, "voxel_size": float("nan")}).encode(), "finite"),
    (json.dumps({"source": [[0, 0, 0]] * 20, "target": [[0, 0, 0]] * 20, "init": [[1, 0, 0, 0], [0, 1, 0, 0],
                 [0, 0, 1, 0], [0, 0, 0, 1]], "trust_radius": float("inf")}).encode(), "finite"),
])
def test_register_bad_json_is_422(client, payload, needle):
    body = is_problem(client.post("/register", content=payload, headers={"content-type": "application/json"}), 422)
    assert needle in body["detail"], body["detail"]


def test_unsupported_content_type_is_422(client):
    is_problem(client.post("/register", content=b"abc", headers={"content-type": "text/plain"}), 422)


def test_oversize_upload_is_413(golden_dir):
    for c in make_client(golden_dir, max_upload_mb=0.01):
        big = b"0 0 0\n" * 5000                                              # 30 kB > 10 kB
        body = is_problem(c.post("/register", files={"source": ("s.xyz", big), "target": ("t.xyz", big)}), 413)
        assert "limit" in body["detail"]


def test_too_many_points_is_413(golden_dir, clouds):
    src, ref = clouds
    for c in make_client(golden_dir, max_points=1000):
        is_problem(c.post("/register", files={"source": ("s.ply", ply_bytes(src)), "target": ("t.ply", ply_bytes(ref))}), 413)
        is_problem(c.post("/register", json={"source": src.tolist(), "target": ref.tolist()}), 413)


def test_unknown_route_and_method_are_problems(client):
    is_problem(client.get("/nope"), 404)
    is_problem(client.get("/register"), 405)


def test_openapi_documents_register(client):
    spec = client.get("/openapi.json").json()
    content = spec["paths"]["/register"]["post"]["requestBody"]["content"]
    assert {"multipart/form-data", "application/json"} <= set(content)


def test_startup_fails_on_contract_mismatch(golden_dir, tmp_path):
    d = tmp_path / "m"
    shutil.copytree(golden_dir, d)
    m = json.loads((d / "manifest.json").read_text())
    m["config"]["pose"]["inlier_threshold"] = 0.5                          # graph metadata now disagrees
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ModelContractError):
        for _ in make_client(d):
            pass


def test_units_mm_gives_the_same_pose_in_mm(client, clouds):
    src, ref = clouds
    a = client.post("/register", json={"source": src.tolist(), "target": ref.tolist(), "seed": 1}).json()
    b = client.post("/register", json={"source": (src * 1000).tolist(), "target": (ref * 1000).tolist(), "seed": 1,
                                       "units": "mm"}).json()
    ta, tb = np.array(a["transformation"]), np.array(b["transformation"])
    np.testing.assert_allclose(tb[:3, :3], ta[:3, :3], atol=1e-6)
    np.testing.assert_allclose(tb[:3, 3], ta[:3, 3] * 1000, atol=1e-3)
    assert a["voxel_size_source"] == "auto" and a["warnings"] == []


def test_bad_units_and_degenerate_clouds_are_422(client, clouds):
    src, ref = clouds
    body = is_problem(client.post("/register", json={"source": src.tolist(), "target": ref.tolist(), "units": "ft"}), 422)
    assert "units" in body["detail"]
    line = np.stack([np.linspace(0, 3, 500), np.zeros(500), np.zeros(500)], 1)
    body = is_problem(client.post("/register", json={"source": line.tolist(), "target": ref.tolist()}), 422)
    assert "source" in body["detail"] and "colinear" in body["detail"]
    same = np.ones((500, 3))
    body = is_problem(client.post("/register", json={"source": src.tolist(), "target": same.tolist()}), 422)
    assert "target" in body["detail"]


def test_scale_warning_when_metres_look_like_millimetres(client, clouds):
    src, ref = clouds
    body = client.post("/register", json={"source": (src * 1000).tolist(), "target": (ref * 1000).tolist()})
    # 1000x too big: the network sees a nearly empty grid, so either a 422 naming the scale or a warning
    if body.status_code == 200:
        assert any("source" in w for w in body.json()["warnings"])
    else:
        is_problem(body, 422)


def test_explicit_voxel_size_is_reported(client, clouds):
    src, ref = clouds
    b = client.post("/register", json={"source": src.tolist(), "target": ref.tolist(), "voxel_size": 0.04}).json()
    assert b["voxel_size"] == 0.04 and b["voxel_size_source"] == "request"
