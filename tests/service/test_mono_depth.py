"""The RGB-only "depth" route of mode=image_to_cloud: NumPy units (edge mask, scale-aware ICP), the mono_depth
manifest contract, the depth graph's wrapper, the route on the golden tiny models and its HTTP errors."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from scipy.spatial import cKDTree

from service.errors import BadInput, ModelContractError
from service.pipeline.image_to_cloud import ImageToCloudPipeline, edge_mask
from service.pipeline.images import Intrinsics
from service.pipeline.manifest import ModelManifest
from service.pipeline.mono_depth import MonoDepthModel, ray_grid
from service.pipeline.pose import apply_transform, make_transform, rotation_error_deg, rotvec_to_matrix, scale_icp
from tests.conftest import GOLDEN, GOLDEN_DEPTH, make_client, random_rigid
from tests.service.test_api import is_problem
from tests.service.test_image_to_cloud import GOLDEN_I2C, post


# ------------------------------------------------------------------------------------------ NumPy units

def test_edge_mask_drops_both_sides_of_a_depth_step_only():
    d = np.full((20, 30), 2.0)
    d[:, 15:] = 3.0                                                     # an occlusion boundary at column 15
    d[:, :5] *= np.linspace(1.0, 1.04, 5)                               # a smooth slope: kept
    ok = edge_mask(d, 0.05)
    assert not ok[:, 14:16].any()
    assert ok[:, :14].all() and ok[:, 16:].all()


def _room(rng: np.random.Generator) -> np.ndarray:
    """Floor, two walls, a table top and a box: parallel surfaces at several distances (what fixes a scale)."""
    def plane(n, lo, hi, axis, value):
        p = rng.uniform(lo, hi, (n, 3))
        p[:, axis] = value
        return p
    return np.concatenate([plane(3000, [0, 0, 0], [4, 4, 0], 2, 0.0), plane(1500, [0, 0, 0], [4, 4, 2.5], 0, 0.0),
                           plane(1500, [0, 0, 0], [4, 4, 2.5], 1, 0.0), plane(600, [1, 1, 0], [2, 2, 0], 2, 0.75),
                           plane(300, [2.5, 0.5, 0], [3, 1, 0.5], 0, 2.5), plane(300, [2.5, 0.5, 0.5], [3, 1, 0.5], 2, 0.5)])


@pytest.mark.parametrize("true_scale", [0.85, 1.0, 1.15])
def test_scale_icp_recovers_the_metric_scale_of_a_shrunk_view(rng, true_scale):
    room = _room(rng)
    t_cam2room = make_transform(random_rigid(rng, 0.0)[:3, :3], np.array([3.5, 3.5, 1.5]))
    cam = apply_transform(np.linalg.inv(t_cam2room), room[rng.random(len(room)) < 0.6])   # a partial view
    lifted = cam / true_scale                                           # a depth net that got the scale wrong
    nudge = make_transform(rotvec_to_matrix(np.deg2rad([0.5, -0.5, 0.8])), np.array([0.03, -0.02, 0.02]))
    init = nudge @ t_cam2room
    s, t = scale_icp(lifted, cKDTree(room), room, init, 0.4, 60, scale_range=(0.7, 1.4))
    assert s == pytest.approx(true_scale, rel=0.01)
    assert rotation_error_deg(t[:3, :3], t_cam2room[:3, :3]) < 0.5
    assert np.linalg.norm(t[:3, 3] - t_cam2room[:3, 3]) < 0.03


def test_scale_icp_keeps_the_scale_inside_its_range(rng):
    room = _room(rng)
    lifted = room / 1.6
    s, _ = scale_icp(lifted, cKDTree(room), room, np.eye(4), 0.3, 40, scale_range=(0.8, 1.25))
    assert 0.8 <= s <= 1.25


def test_ray_grid_matches_the_backprojection_convention():
    k = Intrinsics(100.0, 110.0, 31.5, 23.5)
    r = ray_grid(64, 48, k)
    assert r.shape == (1, 2, 48, 64) and r.dtype == np.float32
    assert r[0, 0, 23, 31] == pytest.approx((31 - 31.5) / 100.0) and r[0, 1, 23, 31] == pytest.approx((23 - 23.5) / 110.0)


# ------------------------------------------------------------------------------------------ model contract

def test_mono_depth_manifest_has_no_schedule_and_one_graph():
    m = ModelManifest.load(GOLDEN_DEPTH)
    assert m.data["variant"] == "mono_depth" and "schedule" not in m.data and set(m.data["graphs"]) == {"depth"}
    assert m.info()["default_num_steps"] is None


def test_depth_model_predicts_at_about_its_training_size():
    m = MonoDepthModel.load(GOLDEN_DEPTH, threads=1)
    for (w, h), want in (((640, 480), (160, 120)), ((160, 120), (160, 120)), ((1280, 720), (184, 104))):
        img = np.random.default_rng(w).integers(0, 255, (h, w, 3), dtype=np.uint8)
        k = Intrinsics(0.9 * w, 0.9 * w, w / 2 - 0.5, h / 2 - 0.5)
        d, ks, ms = m.predict(img, k)
        assert (d.shape[1], d.shape[0]) == want and d.dtype == np.float32 and ms >= 0
        assert m.min_depth <= d.min() and d.max() <= m.max_depth
        sx = want[0] / w
        assert ks.fx == pytest.approx(k.fx * sx) and ks.cx == pytest.approx((k.cx + 0.5) * sx - 0.5)


def test_broken_or_wrong_depth_models_are_refused(tmp_path):
    with pytest.raises(ModelContractError, match="mono_depth"):
        MonoDepthModel.load(GOLDEN, 1)                                  # a rigid manifest
    d = tmp_path / "depth"
    shutil.copytree(GOLDEN_DEPTH, d)
    man = json.loads((d / "manifest.json").read_text())
    man["graphs"]["mask"] = man["graphs"].pop("depth")
    (d / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ModelContractError, match="'depth' graph"):
        ModelManifest.load(d)
    shutil.rmtree(d)
    shutil.copytree(GOLDEN_DEPTH, d)
    (d / "depth.onnx").write_bytes(b"corrupt")
    with pytest.raises(ModelContractError, match="sha256"):
        for _ in make_client(GOLDEN, depth_model_dir=d):
            pass


# ------------------------------------------------------------------------------------------ the route

@pytest.fixture(scope="module")
def sample():
    from models.data.rgbd import TEST_SEEDS, make_rgbd_sample
    return make_rgbd_sample(TEST_SEEDS[1], 160, 120)


@pytest.fixture(scope="module")
def pipeline():
    from service.pipeline import RegistrationPipeline
    return ImageToCloudPipeline.load(RegistrationPipeline.load(GOLDEN, threads=1), None, 1, GOLDEN_DEPTH)


def _k(s) -> Intrinsics:
    return Intrinsics(s.K[0, 0], s.K[1, 1], s.K[0, 2], s.K[1, 2])


def test_depth_route_answers_with_a_pose_pixels_and_a_scale(pipeline, sample):
    img = np.repeat(np.repeat(sample.image, 2, 0), 2, 1)                 # 320 x 240: lifted at 160 x 120
    k = Intrinsics(sample.K[0, 0] * 2, sample.K[1, 1] * 2, sample.K[0, 2] * 2 + 0.5, sample.K[1, 2] * 2 + 0.5)
    r = pipeline.register(img, sample.cloud, k, num_hypotheses=1)
    assert r.route == "depth" and r.used_depth is False and r.registered
    assert r.model["name"] == "diffreg-depth-tiny"
    np.testing.assert_allclose(r.transformation[:3, :3] @ r.transformation[:3, :3].T, np.eye(3), atol=1e-6)
    assert 0.8 * 0.9 - 1e-9 <= r.depth_scale_correction <= 1.25 * 1.1 + 1e-9
    rows = r.correspondences
    assert len(rows) and (rows[:, 0] >= 0).all() and (rows[:, 0] < 320).all() and (rows[:, 1] < 240).all()
    assert 0 < r.num_depth_points <= 160 * 120
    assert {"depth_net", "depth", "scale", "backbone"} <= set(r.timings_ms)


def test_route_choice_errors(pipeline, sample):
    with pytest.raises(BadInput, match="not available"):
        pipeline.register(sample.image, sample.cloud, _k(sample), rgb_route="matching")
    with pytest.raises(BadInput, match="one of"):
        pipeline.register(sample.image, sample.cloud, _k(sample), rgb_route="pnp")
    assert pipeline.rgb_routes() == ["depth"]


@pytest.fixture(scope="module")
def depth_only_client():
    yield from make_client(GOLDEN, min_points=10, ort_threads=1, i2c_model_dir="none")


def test_http_depth_route_and_its_bad_inputs(depth_only_client, sample):
    r = post(depth_only_client, sample, depth=False, num_hypotheses=1)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["route"] == "depth" and body["used_depth"] is False and "depth_scale_correction" in body
    assert body["model"]["name"] == "diffreg-depth-tiny"
    body = is_problem(post(depth_only_client, sample, depth=False, rgb_route="matching"), 422)
    assert "not available" in body["detail"]
    body = is_problem(post(depth_only_client, sample, depth=False, rgb_route="pnp"), 422)
    assert "rgb_route" in body["detail"]
    # with a depth map the route is rgbd whatever rgb_route says
    body = post(depth_only_client, sample, num_hypotheses=1, rgb_route="depth").json()
    assert body["route"] == "rgbd" and body["used_depth"] is True


def test_both_rgb_models_can_be_loaded_and_chosen(sample):
    for c in make_client(GOLDEN, min_points=10, ort_threads=1, i2c_model_dir=GOLDEN_I2C):
        a = post(c, sample, depth=False, num_hypotheses=1).json()
        b = post(c, sample, depth=False, num_hypotheses=1, num_steps=1, rgb_route="matching").json()
        assert (a["route"], b["route"]) == ("depth", "matching")
        assert (a["model"]["name"], b["model"]["name"]) == ("diffreg-depth-tiny", "diffreg-i2c-tiny")


def test_small_images_are_lifted_at_the_model_pixel_count(pipeline, sample):
    """A 16 x 16 crop is resized up to about the training pixel count (136 x 136), not lifted at 256 points."""
    r = pipeline.register(sample.image[:16, :16], sample.cloud, Intrinsics(20.0, 20.0, 7.5, 7.5), num_hypotheses=1)
    assert r.route == "depth" and r.image_size == (16, 16)
    assert 1000 < r.num_depth_points <= 136 * 136
    rows = r.correspondences
    assert (rows[:, 0] > -0.5).all() and (rows[:, 0] < 15.5).all()     # pixels of the uploaded 16 x 16 image


def test_several_coarse_scales_keep_the_most_trusted_answer(pipeline, sample, monkeypatch):
    """LIFT["coarse_scales"]: the lifted cloud is registered at each scale, one answer is kept, and the scale
    reported is the coarse one times the fitted correction."""
    import service.pipeline.image_to_cloud as i2c
    monkeypatch.setitem(i2c.LIFT, "coarse_scales", (0.5, 1.0))
    calls = []
    real = pipeline.rigid.register

    def spy(src, *a, **kw):
        calls.append((float(np.median(np.linalg.norm(src, axis=1))), kw.get("escalate_to")))
        return real(src, *a, **kw)
    monkeypatch.setattr(pipeline.rigid, "register", spy)
    r = pipeline.register(sample.image, sample.cloud, _k(sample), num_hypotheses=1)
    assert len(calls) == 2 and calls[0][0] == pytest.approx(0.5 * calls[1][0]) and calls[0][1] is None
    assert r.route == "depth" and 0.5 * 0.8 * 0.9 - 1e-9 <= r.depth_scale_correction <= 1.25 * 1.1 + 1e-9
