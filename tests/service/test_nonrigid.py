"""mode=nonrigid: NumPy units (flow interpolation, noise), the golden tiny non-rigid model end to end, HTTP."""
from __future__ import annotations

import json

import numpy as np
import pytest

from service.pipeline.ddim import initial_noise
from service.pipeline.nonrigid import NonRigidPipeline, interpolate_flow, refine_anchors
from service.pipeline.pose import batched_kabsch
from tests.conftest import GOLDEN, GOLDEN_NONRIGID, make_client, poll_job
from tests.service.test_api import is_problem, ply_bytes


# ------------------------------------------------------------------------------------------ NumPy units

def test_interpolate_flow_reproduces_a_smooth_field(rng):
    anchors = rng.uniform(-1, 1, (400, 3))
    field = lambda p: np.stack([0.1 * p[:, 0], -0.05 * p[:, 1] ** 2, 0.02 + 0 * p[:, 2]], 1)  # noqa: E731
    pts = rng.uniform(-0.9, 0.9, (2000, 3))
    flow, ok = interpolate_flow(pts, anchors, field(anchors), 3, 0.5, np.zeros_like(pts))
    assert ok.all()
    assert np.abs(flow - field(pts)).max() < 0.03


def test_interpolate_flow_uses_fallback_far_from_anchors():
    anchors = np.zeros((4, 3)) + [[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]]
    pts = np.array([[0.005, 0.0, 0.0], [5.0, 0.0, 0.0]])
    fallback = np.array([[9.0, 9, 9], [7.0, 7, 7]])
    flow, ok = interpolate_flow(pts, anchors, np.ones((4, 3)), 3, 0.1, fallback)
    assert ok.tolist() == [True, False]
    np.testing.assert_allclose(flow[0], 1.0)
    np.testing.assert_allclose(flow[1], 7.0)


def test_interpolate_flow_without_anchors_is_the_fallback():
    pts = np.ones((5, 3))
    flow, ok = interpolate_flow(pts, np.zeros((0, 3)), np.zeros((0, 3)), 3, 0.1, pts * 2)
    assert not ok.any() and np.array_equal(flow, pts * 2)


def _rotation(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], 1),
                     np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], 1),
                     np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], 1)], 1)


def test_batched_kabsch_recovers_each_motion_and_ignores_zero_weights(rng):
    rot, t = _rotation(rng, 5), rng.normal(size=(5, 3))
    p = rng.normal(size=(5, 12, 3))
    q = np.einsum("nij,nkj->nki", rot, p) + t[:, None]
    w = np.ones((5, 12))
    q[:, 0] += 10.0                                                  # an outlier per set, weighted out
    w[:, 0] = 0.0
    r2, t2 = batched_kabsch(p, q, w)
    np.testing.assert_allclose(r2, rot, atol=1e-9)
    np.testing.assert_allclose(t2, t, atol=1e-9)
    assert np.allclose(np.linalg.det(r2), 1.0)


def _bent_sheet(rng, n=300):
    """Anchors on a 1 m sheet bent about the y axis: source p, true target positions (smooth, locally rigid)."""
    p = np.stack([rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n), np.zeros(n)], 1)
    ang = 0.6 * p[:, 0]                                              # bend: x -> arc of radius 1/0.6
    true = np.stack([np.sin(ang) / 0.6, p[:, 1], (1 - np.cos(ang)) / 0.6], 1) + [0.3, -0.1, 0.2]
    return p, true


def test_refine_anchors_averages_grid_error_and_drops_a_jump(rng):
    """Targets off by up to 2.5 cm along the surface (a 5 cm superpoint grid): the refined ones are much closer;
    a match that jumps 40 cm away is dropped and does not pull its neighbours."""
    p, true = _bent_sheet(rng)
    q = true + np.concatenate([rng.uniform(-0.025, 0.025, (len(p), 2)), np.zeros((len(p), 1))], 1)
    q[7] += [0.4, 0.0, 0.0]
    refined, keep, rot, t = refine_anchors(p, q, np.ones(len(p)))
    assert not keep[7] and keep.sum() >= len(p) - 3
    raw = np.linalg.norm(np.delete(q - true, 7, 0), axis=1)
    err = np.linalg.norm(np.delete(refined - true, 7, 0), axis=1)
    assert np.median(err) < 0.4 * np.median(raw), (np.median(err), np.median(raw))
    assert err.max() < 0.03
    np.testing.assert_allclose(refined, np.einsum("nij,nj->ni", rot, p) + t)


def test_refine_anchors_few_anchors_pass_through():
    p = np.zeros((3, 3)) + [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]]
    q, keep, rot, t = refine_anchors(p, p + 0.05, np.ones(3))
    assert keep.all() and np.allclose(q, p + 0.05) and np.allclose(rot, np.eye(3))
    assert np.allclose(np.einsum("nij,nj->ni", rot, p) + t, q)


def test_interpolate_flow_with_local_rotations_follows_a_rotation(rng):
    """A rigid rotation about a far axis: anchors carrying their rotation reproduce it between anchors; blending
    translations alone cannot (the field is not constant)."""
    rot = _rotation(np.random.default_rng(5), 1)[0]
    anchors = rng.uniform(-1, 1, (60, 3))
    field = lambda x: x @ rot.T - x  # noqa: E731
    pts = rng.uniform(-0.9, 0.9, (500, 3))
    zero = np.zeros_like(pts)
    plain, ok = interpolate_flow(pts, anchors, field(anchors), 3, 5.0, zero)
    rigid, ok2 = interpolate_flow(pts, anchors, field(anchors), 3, 5.0, zero, np.repeat(rot[None], 60, 0))
    assert ok.all() and ok2.all()
    np.testing.assert_allclose(rigid, field(pts), atol=1e-9)
    assert np.abs(plain - field(pts)).max() > 0.05


def test_deformable_noise_is_standard_normal_and_rigid_is_bounded():
    g = initial_noise("deformable", np.random.default_rng(0), (300, 300), 1.5)
    assert abs(g.mean()) < 0.02 and abs(g.std() - 1) < 0.02 and g.dtype == np.float32
    r = initial_noise("rigid", np.random.default_rng(0), (300, 300), 1.5)
    assert np.abs(r).max() < 1.5
    with pytest.raises(ValueError):
        initial_noise("poisson", np.random.default_rng(0), (2, 2), 1.0)


# ------------------------------------------------------------------------------------------ golden pipeline

@pytest.fixture(scope="module")
def pair():
    from models.data.deforming import TEST_SEEDS, pairs_in_range
    p = pairs_in_range(TEST_SEEDS[0], 0.45, 1.01, 1, np.random.default_rng(0))[0]
    return p.src, p.ref


@pytest.mark.parametrize("refine", [False, True])
def test_golden_pipeline_flow_covers_every_source_point(pair, refine):
    pipe = NonRigidPipeline.load(GOLDEN_NONRIGID, threads=1)
    pipe.flow_cfg["refine"] = refine
    src, ref = pair
    r = pipe.register(src, ref, num_steps=2, match_threshold=0.0)
    assert r.flow.shape == src.shape and np.isfinite(r.flow).all()
    assert r.flow_support.shape == (len(src),)
    assert r.correspondences.shape[1] == 3 and len(r.correspondences) > 0
    assert r.correspondences[:, 0].max() < len(src) and r.correspondences[:, 1].max() < len(ref)
    assert r.num_steps == 2 and {"backbone", "denoise", "flow", "total"} <= set(r.timings_ms)
    again = pipe.register(src, ref, num_steps=2, match_threshold=0.0)
    assert np.array_equal(again.flow, r.flow)                          # same seed, same answer


def test_golden_pipeline_without_any_correspondence_falls_back_everywhere(pair):
    """A threshold no plan entry reaches: no anchors to refine, the flow is the (identity-rotation) fallback
    everywhere, finite, and every point is reported unsupported."""
    pipe = NonRigidPipeline.load(GOLDEN_NONRIGID, threads=1)
    pipe.flow_cfg["refine"] = True
    src, ref = pair
    r = pipe.register(src, ref, num_steps=1, match_threshold=0.99)
    assert r.correspondences.shape == (0, 3) and r.rigid_inlier_ratio == 0.0
    assert r.flow.shape == src.shape and np.isfinite(r.flow).all() and not r.flow_support.any()


def test_rigid_manifest_is_refused_as_nonrigid():
    from service.errors import ModelContractError
    with pytest.raises(ModelContractError, match="nonrigid"):
        NonRigidPipeline.load(GOLDEN, threads=1)


# ------------------------------------------------------------------------------------------ HTTP

@pytest.fixture(scope="module")
def client():
    yield from make_client(GOLDEN, min_points=10)


def _post(client, src, ref, **fields):
    files = {"source": ("s.ply", ply_bytes(src)), "target": ("t.ply", ply_bytes(ref))}
    return client.post("/register", files=files, data={k: str(v) for k, v in fields.items()})


def test_http_nonrigid_flow_and_warped(client, pair):
    src, ref = pair
    r = _post(client, src, ref, mode="nonrigid", num_steps=2, match_threshold=0.0, return_warped="true")
    assert r.status_code == 200, r.text
    body = r.json()
    from service.schemas import NonRigidResponse
    NonRigidResponse.model_validate(body)                              # the documented shape
    assert body["mode"] == "nonrigid" and body["model"]["name"] == "diffreg-nonrigid-tiny"
    flow = np.asarray(body["flow"])
    assert flow.shape == src.shape
    np.testing.assert_allclose(np.asarray(body["warped_source"]), src.astype(np.float32) + flow, atol=2e-5)
    assert body["num_correspondences"] == len(body["correspondences"]) > 0
    assert 0.0 <= body["flow_supported_ratio"] <= 1.0
    assert len(body["unsupported_indices"]) == round((1 - body["flow_supported_ratio"]) * len(src))
    assert np.asarray(body["transformation"]).shape == (4, 4)


def test_http_nonrigid_units_scale_the_flow(client, pair):
    src, ref = pair
    m = _post(client, src, ref, mode="nonrigid", num_steps=1, match_threshold=0.0).json()
    cm = _post(client, src * 100, ref * 100, mode="nonrigid", num_steps=1, match_threshold=0.0, units="cm").json()
    np.testing.assert_allclose(np.asarray(cm["flow"]), np.asarray(m["flow"]) * 100, atol=1e-3)


@pytest.mark.parametrize("fields, msg", [
    ({"mode": "nonrigid", "dof": "4"}, "dof"),
    ({"mode": "nonrigid", "init": json.dumps(np.eye(4).tolist())}, "init"),
    ({"mode": "nonrigid", "num_hypotheses": "3"}, "num_hypotheses"),
    ({"mode": "nonrigid", "return_steps": "true"}, "return_steps"),
    ({"return_warped": "true"}, "mode=nonrigid"),
    ({"match_threshold": "0.3"}, "mode=nonrigid"),
    ({"mode": "nonrigid", "match_threshold": "1.5"}, "match_threshold"),
    ({"mode": "affine"}, "mode"),
])
def test_http_nonrigid_bad_options(client, pair, fields, msg):
    src, ref = pair
    body = is_problem(_post(client, src[:500], ref[:500], **fields), 422)
    assert msg in body["detail"]


def test_http_nonrigid_png_is_refused(client, pair):
    src, ref = pair
    files = {"source": ("s.ply", ply_bytes(src)), "target": ("t.ply", ply_bytes(ref))}
    body = is_problem(client.post("/register.png", files=files, data={"mode": "nonrigid"}), 422)
    assert "rigid" in body["detail"]


def test_http_nonrigid_json_body_and_jobs(client, pair):
    src, ref = pair
    doc = {"source": src[::4].tolist(), "target": ref[::4].tolist(), "mode": "nonrigid", "num_steps": 1}
    r = client.post("/register", json=doc)
    assert r.status_code == 200, r.text
    assert len(r.json()["flow"]) == len(doc["source"])
    j = client.post("/jobs", json=doc)
    assert j.status_code == 202
    v = poll_job(client, j.headers["location"], attempts=200)
    assert v["status"] == "succeeded", v
    assert v["result"]["mode"] == "nonrigid"


def test_models_and_readyz_list_both_modes(client):
    models = client.get("/models").json()["models"]
    assert [m["mode"] for m in models] == ["rigid", "nonrigid"]
    assert models[1]["variant"] == "nonrigid"
    assert set(client.get("/readyz").json()["modes"]) == {"rigid", "nonrigid"}


def test_nonrigid_unavailable_is_a_clear_422(pair):
    src, ref = pair
    for c in make_client(GOLDEN, min_points=10, nonrigid_model_dir="none"):
        body = is_problem(_post(c, src[:500], ref[:500], mode="nonrigid"), 422)
        assert "DIFFREG_NONRIGID_MODEL_DIR" in body["detail"]
        assert [m["mode"] for m in c.get("/models").json()["models"]] == ["rigid"]
