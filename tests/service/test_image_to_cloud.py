"""mode=image_to_cloud: NumPy units (back-projection, reprojection, mutual max, PnP), image decoding and its
errors, the HTTP wiring on the golden tiny models (RGB-D through the rigid model, RGB only through the tiny
random i2c model), and one pose check with the trained rigid model on a synthetic RGB-D sample."""
from __future__ import annotations

import io
import json
import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from service.errors import BadInput, TooLarge
from service.pipeline.image_to_cloud import (ImageToCloudPipeline, backproject, mutual_max, project,
                                             reprojection_errors, solve_pnp)
from service.pipeline.images import (Intrinsics, check_depth, check_intrinsics, decode_depth, decode_image)
from service.pipeline.pose import make_transform
from tests.conftest import GOLDEN, ROOT, TRAINED, make_client, poll_job, random_rigid
from tests.service.test_api import is_problem, ply_bytes

# python export/export_i2c.py --tiny-random --set pose.min_confidence=0.0 --out tests/golden/tiny-i2c
# (min_confidence 0: a random model's plan is nearly uniform, so no match would pass the trained threshold)
GOLDEN_I2C = ROOT / "tests" / "golden" / "tiny-i2c"
K160 = Intrinsics(146.25, 146.25, 80.0, 60.0)


def png(a: np.ndarray) -> bytes:
    b = io.BytesIO()
    Image.fromarray(a).save(b, format="PNG")
    return b.getvalue()


def jpeg(a: np.ndarray) -> bytes:
    b = io.BytesIO()
    Image.fromarray(a).save(b, format="JPEG", quality=90)
    return b.getvalue()


def png_header_only(width: int, height: int, bit_depth: int = 8, colour: int = 2) -> bytes:
    """A PNG whose IHDR declares width x height, followed by one tiny IDAT: a decompression-bomb header."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


# ------------------------------------------------------------------------------------------ NumPy units

def test_backproject_inverts_projection_and_subsamples_on_a_grid():
    h, w = 120, 160
    depth = np.full((h, w), 2000, np.uint16)
    depth[:10] = 0
    depth[10:12] = 65535                                               # saturated = invalid too
    pts, pix = backproject(depth, K160, 1000.0)
    assert len(pts) == (h - 12) * w
    np.testing.assert_allclose(pts[:, 2], 2.0)
    uv, z = project(np.eye(4), K160, pts)
    np.testing.assert_allclose(uv, pix, atol=1e-9)
    sub, spix = backproject(depth, K160, 1000.0, max_points=2000)
    assert len(sub) <= 2000 and len(sub) > 1000
    assert set(np.unique(spix[:, 0] % 3)) == {0}                       # every 3rd column: spread, not a crop


def test_reprojection_errors_under_a_known_pose(rng):
    t = make_transform(random_rigid(rng, 0.0)[:3, :3], np.zeros(3))
    cam = rng.uniform([-1, -1, 2], [1, 1, 4], (50, 3))                 # points in front of the camera
    cloud = (cam - t[:3, 3]) @ t[:3, :3]                               # cloud = T^-1 cam
    uv, _ = project(np.eye(4), K160, cam)
    err = reprojection_errors(t, K160, cloud, uv)
    assert err.max() < 1e-6
    uv2 = uv + [3.0, 4.0]
    np.testing.assert_allclose(reprojection_errors(t, K160, cloud, uv2), 5.0, atol=1e-6)
    behind = reprojection_errors(np.diag([1.0, 1.0, -1.0, 1.0]) @ np.eye(4), K160, cam, uv)
    assert np.isinf(behind).all()


def test_mutual_max_keeps_entries_that_win_row_and_column():
    plan = np.array([[0.9, 0.1, 0.0], [0.8, 0.05, 0.0], [0.0, 0.0, 0.3]])
    got = mutual_max(plan, 0.2)
    assert got[:, :2].tolist() == [[0, 0], [2, 2]]
    assert mutual_max(plan, 0.5)[:, :2].tolist() == [[0, 0]]


@pytest.mark.parametrize("solver", ["epnp", "ap3p", "sqpnp"])
def test_solve_pnp_recovers_a_pose_despite_outliers(rng, solver):
    pytest.importorskip("cv2")
    t = make_transform(random_rigid(rng, 0.0)[:3, :3], np.array([0.2, -0.1, 0.3]))
    cam = rng.uniform([-1.5, -1, 1.5], [1.5, 1, 4], (120, 3))
    cloud = (cam - t[:3, 3]) @ t[:3, :3]
    uv, _ = project(np.eye(4), K160, cam)
    uv[:40] = rng.uniform([0, 0], [160, 120], (40, 2))                 # a third are wrong matches
    est, inl = solve_pnp(uv, cloud, K160, 2.0, 1000, seed=0, solver=solver)
    assert est is not None and inl[40:].all() and inl[:40].mean() < 0.2
    np.testing.assert_allclose(est, t, atol=1e-5)
    assert solve_pnp(uv[:5], cloud[:5], K160, 2.0, 100, 0)[0] is None  # under 6 correspondences: no pose
    with pytest.raises(ValueError, match="one of"):
        solve_pnp(uv, cloud, K160, 2.0, 10, 0, solver="p3p-typo")


def test_intrinsics_scaling_keeps_pixel_centres():
    k = Intrinsics(585.0, 585.0, 320.0, 240.0)
    s = k.scaled(0.25)
    assert (s.fx, s.cx, s.cy) == (146.25, 79.625, 59.625)
    # the same 3-D point lands on corresponding pixel centres: u_small = (u + 0.5) s - 0.5
    p = np.array([[0.3, -0.2, 2.0]])
    u = project(np.eye(4), k, p)[0][0]
    us = project(np.eye(4), s, p)[0][0]
    np.testing.assert_allclose(us, (u + 0.5) * 0.25 - 0.5)


# ------------------------------------------------------------------------------------------ decoding

def test_decode_png_jpeg_grey_and_rgba():
    rgb = (np.arange(40 * 30 * 3) % 251).astype(np.uint8).reshape(30, 40, 3)
    got, notes = decode_image(png(rgb))
    assert np.array_equal(got, rgb) and notes == []
    assert decode_image(jpeg(rgb))[0].shape == (30, 40, 3)
    assert decode_image(png(rgb[..., 0]))[0].shape == (30, 40, 3)      # grey -> RGB
    rgba = np.concatenate([rgb, np.full((30, 40, 1), 7, np.uint8)], 2)
    assert np.array_equal(decode_image(png(rgba))[0], rgb)             # alpha dropped


def test_decode_depth_16_bit_and_refusals():
    d = (np.arange(40 * 30) * 3).astype(np.uint16).reshape(30, 40)
    assert np.array_equal(decode_depth(png(d)), d)
    with pytest.raises(BadInput, match="16-bit"):
        decode_depth(png((d % 256).astype(np.uint8)))                  # 8-bit depth
    with pytest.raises(BadInput, match="16-bit"):
        decode_depth(png(np.zeros((30, 40, 3), np.uint8)))             # a colour PNG as depth
    with pytest.raises(BadInput, match="not a PNG"):
        decode_depth(jpeg(np.zeros((30, 40, 3), np.uint8)))
    with pytest.raises(BadInput, match="16-bit or float"):
        decode_image(png(d))                                           # depth sent as the image


@pytest.mark.parametrize("data, exc, msg", [
    (b"", BadInput, "empty"),
    (b"definitely not an image" * 10, BadInput, "not a PNG or JPEG"),
    (b"\x89PNG\r\n\x1a\n" + b"\0" * 40, BadInput, "unreadable"),
    (png_header_only(5000, 5000), TooLarge, "limit"),                  # over our cap (header only, 120 bytes)
    (png_header_only(100_000, 100_000), TooLarge, "pixels"),                 # over Pillow's own bomb limit too
    (png_header_only(8, 8), BadInput, "at least"),
])
def test_decode_image_rejects(data, exc, msg):
    with pytest.raises(exc, match=msg):
        decode_image(data, max_pixels=4096 * 4096)


def test_truncated_image_is_422_not_500():
    rgb = np.random.default_rng(0).integers(0, 255, (60, 80, 3), dtype=np.uint8)
    data = png(rgb)
    with pytest.raises(BadInput, match="corrupt"):
        decode_image(data[: len(data) // 2])


def test_check_depth_and_intrinsics():
    with pytest.raises(BadInput, match="registered to the image"):
        check_depth(np.ones((30, 40), np.uint16), (60, 80, 3), 10)
    with pytest.raises(BadInput, match="every pixel is 0"):
        check_depth(np.zeros((30, 40), np.uint16), (30, 40, 3), 10)
    one = np.zeros((30, 40), np.uint16)
    one[3, 4] = 1000
    with pytest.raises(BadInput, match="only 1 valid"):
        check_depth(one, (30, 40, 3), 10)
    assert check_intrinsics({"fx": 1, "fy": 2, "cx": 3, "cy": 4}, 40, 30).fy == 2.0
    with pytest.raises(BadInput, match="outside"):
        check_intrinsics({"fx": 1, "fy": 2, "cx": 300, "cy": 4}, 40, 30)
    with pytest.raises(BadInput, match="> 0"):
        check_intrinsics({"fx": -1, "fy": 2, "cx": 3, "cy": 4}, 40, 30)
    with pytest.raises(BadInput, match="JSON object"):
        check_intrinsics({"fx": 1}, 40, 30)


# ------------------------------------------------------------------------------------------ HTTP (golden)

@pytest.fixture(scope="module")
def sample():
    from models.data.rgbd import TEST_SEEDS, make_rgbd_sample
    return make_rgbd_sample(TEST_SEEDS[0], 160, 120)


@pytest.fixture(scope="module")
def client():
    yield from make_client(GOLDEN, min_points=10, ort_threads=1, i2c_model_dir=GOLDEN_I2C)


def intrinsics_of(s) -> str:
    return json.dumps({"fx": s.K[0, 0], "fy": s.K[1, 1], "cx": s.K[0, 2], "cy": s.K[1, 2]})


def post(client, s, *, image=True, depth=True, cloud=True, path="/register", **fields):
    files = {}
    if image:
        files["image"] = ("rgb.png", png(s.image) if image is True else image)
    if depth:
        files["depth"] = ("depth.png", png(s.depth) if depth is True else depth)
    if cloud:
        files["cloud"] = ("cloud.ply", ply_bytes(s.cloud) if cloud is True else cloud)
    data = {"mode": "image_to_cloud", "intrinsics": intrinsics_of(s), **fields}
    return client.post(path, files=files, data={k: str(v) for k, v in data.items() if v is not None})


def test_http_rgbd_answer_shape(client, sample):
    from service.schemas import ImageToCloudResponse
    r = post(client, sample, num_hypotheses=1)
    assert r.status_code == 200, r.text
    body = r.json()
    ImageToCloudResponse.model_validate(body)
    assert body["mode"] == "image_to_cloud" and body["used_depth"] is True and body["registered"] is True
    assert body["model"]["name"] == "diffreg-pc2pc-tiny"
    t = np.asarray(body["transformation"])
    assert t.shape == (4, 4) and np.allclose(t[3], [0, 0, 0, 1])
    np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-6)
    rows = np.asarray(body["correspondences"])
    assert body["num_correspondences"] == len(rows) > 0 and rows.shape[1] == 5
    assert (rows[:, 0] >= 0).all() and (rows[:, 0] < 160).all() and (rows[:, 1] < 120).all()
    assert (rows[:, 2] < len(sample.cloud)).all()
    assert body["num_inliers"] == int(((rows[:, 4] >= 0) & (rows[:, 4] < body["inlier_threshold_px"])).sum())
    assert body["image_size"] == {"width": 160, "height": 120} and body["num_depth_points"] > 1000
    ms = body["timings_ms"]
    assert {"backproject", "preprocess", "backbone", "chains", "denoise", "pose", "total"} <= set(ms)
    # total is wall time: the stages plus the chains' wall time, not their (overlapping) per-chain sums
    staged = sum(ms[k] for k in ("backproject", "preprocess", "backbone", "chains", "refine", "polish", "evaluate",
                                 "correspondences") if k in ms)
    assert staged <= ms["total"] + 1.0 and ms["total"] < staged + 50.0
    assert set(body["num_superpoints"]) == {"depth", "cloud"}


def test_http_rgb_only_with_the_tiny_i2c_model(client, sample):
    r = post(client, sample, depth=False, num_hypotheses=1, num_steps=2, rgb_route="matching")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["used_depth"] is False and body["model"]["name"] == "diffreg-i2c-tiny"
    assert body["route"] == "matching" and "depth_scale_correction" not in body
    assert body["num_steps"] == 2 and body["num_superpoints"]["patches"] == 300
    assert np.asarray(body["transformation"]).shape == (4, 4)
    assert body["registered"] or body["status"] == "failed"            # a random model may find no pose


def test_models_and_readyz_list_image_to_cloud(client):
    ready = client.get("/readyz").json()
    assert ready["image_to_cloud"]["rgbd"]["available"] and ready["image_to_cloud"]["rgb"]["available"]
    assert ready["image_to_cloud"]["rgb"]["routes"] == ["depth", "matching"]         # the default first
    m = client.get("/models").json()["image_to_cloud"]
    assert m["rgb"]["variant"] == "mono_depth" and m["rgbd"]["model"]["name"] == "diffreg-pc2pc-tiny"
    assert set(m["rgb"]["routes"]) == {"depth", "matching"} and m["rgb"]["routes"]["matching"]["variant"] == "i2c"
    spec = client.get("/openapi.json").json()
    form = spec["paths"]["/register"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert any("image" in s["properties"] for s in form["oneOf"])
    assert "ImageToCloudResponse" in spec["components"]["schemas"]


def _8bit(s):
    return png((s.depth // 16).astype(np.uint8))


@pytest.mark.parametrize("kw, status, msg", [
    ({"depth": "8bit"}, 422, "16-bit"),
    ({"depth": np.zeros((60, 80), np.uint16)}, 422, "registered to the image"),
    ({"depth": np.zeros((120, 160), np.uint16)}, 422, "every pixel is 0"),
    ({"image": b"GIF89a not really"}, 422, "image: not a PNG or JPEG"),
    ({"image": png_header_only(5000, 5000)}, 413, "image"),
    ({"cloud": b"garbage"}, 422, "cloud"),
    ({"cloud": False}, 422, "missing file field 'cloud'"),
    ({"image": False}, 422, "missing file field 'image'"),
    ({"intrinsics": "{fx: 1"}, 422, "intrinsics: not a JSON object"),
    ({"intrinsics": '{"fx": 100, "fy": 100, "cx": 80}'}, 422, "intrinsics.cy"),
    ({"intrinsics": '{"fx": -5, "fy": 100, "cx": 80, "cy": 60}'}, 422, "intrinsics.fx"),
    ({"intrinsics": '{"fx": 100, "fy": 100, "cx": 800, "cy": 60}'}, 422, "outside"),
    ({"intrinsics": None}, 422, "needs intrinsics"),
    ({"depth_scale": "0"}, 422, "depth_scale"),
    ({"dof": "4"}, 422, "not available with mode=image_to_cloud"),
])
def test_http_bad_inputs_are_problems(client, sample, kw, status, msg):
    kw = dict(kw)
    if isinstance(kw.get("depth"), str):
        kw["depth"] = _8bit(sample)
    for key in ("depth", "image"):
        if isinstance(kw.get(key), np.ndarray):
            kw[key] = png(kw[key])
    body = is_problem(post(client, sample, **kw), status)
    assert msg in body["detail"], body["detail"]


def test_http_wrong_shapes_of_request(client, sample):
    # JSON bodies cannot carry images
    body = is_problem(client.post("/register", json={"mode": "image_to_cloud", "source": [[0, 0, 0]]}), 422)
    assert "multipart" in body["detail"]
    # image-to-cloud options in a rigid request
    pts = sample.cloud[:500].tolist()
    body = is_problem(client.post("/register", json={"source": pts, "target": pts, "intrinsics":
                                                     {"fx": 1, "fy": 1, "cx": 0, "cy": 0}}), 422)
    assert "need mode=image_to_cloud" in body["detail"]
    # image / cloud files without the mode
    r = client.post("/register", files={"image": ("a.png", png(sample.image)), "cloud": ("c.ply", b"x")})
    assert "mode=image_to_cloud" in is_problem(r, 422)["detail"]
    # source / target with the mode
    files = {"source": ("s.ply", ply_bytes(sample.cloud)), "image": ("a.png", png(sample.image)),
             "cloud": ("c.ply", ply_bytes(sample.cloud))}
    r = client.post("/register", files=files, data={"mode": "image_to_cloud", "intrinsics": intrinsics_of(sample)})
    assert "unknown file field" in is_problem(r, 422)["detail"]


def test_rgb_only_without_a_model_is_a_clear_422(sample):
    for c in make_client(GOLDEN, min_points=10, ort_threads=1, i2c_model_dir="none", depth_model_dir="none"):
        body = is_problem(post(c, sample, depth=False), 422)
        assert "depth" in body["detail"] and "DIFFREG_I2C_MODEL_DIR" in body["detail"]
        assert "DIFFREG_DEPTH_MODEL_DIR" in body["detail"]
        assert c.get("/readyz").json()["image_to_cloud"]["rgb"]["available"] is False
        assert c.get("/models").json()["image_to_cloud"]["rgb"] is None


def test_jobs_run_image_to_cloud(client, sample):
    j = post(client, sample, path="/jobs", depth=False, num_hypotheses=1, num_steps=1)
    assert j.status_code == 202, j.text
    v = poll_job(client, j.headers["location"], attempts=400)
    assert v["status"] == "succeeded", v
    assert v["result"]["mode"] == "image_to_cloud" and v["result"]["used_depth"] is False
    assert v["result"]["route"] == "depth"


def test_broken_i2c_model_keeps_the_server_from_starting(tmp_path):
    import shutil

    from service.errors import ModelContractError
    d = tmp_path / "i2c"
    shutil.copytree(GOLDEN_I2C, d)
    (d / "denoiser.onnx").write_bytes(b"corrupt")
    with pytest.raises(ModelContractError):
        for _ in make_client(GOLDEN, i2c_model_dir=d):
            pass
    with pytest.raises(ModelContractError, match="i2c"):
        from service.pipeline.image_to_cloud import I2CModel
        I2CModel.load(GOLDEN, 1)                                       # a rigid manifest is not an i2c model


# ------------------------------------------------------------------------------------------ trained rigid model

@pytest.mark.skipif(not (TRAINED / "manifest.json").is_file(), reason="trained rigid model not in artifacts/")
def test_trained_rigid_model_finds_the_camera_pose_from_rgbd():
    from models.data.rgbd import TEST_SEEDS, make_rgbd_sample
    from service.pipeline import RegistrationPipeline
    from service.pipeline.manifest import ModelManifest
    s = make_rgbd_sample(TEST_SEEDS[2], 320, 240)
    rigid = RegistrationPipeline(ModelManifest.load(TRAINED), threads=1)   # the pose only: no calibration needed
    k = Intrinsics(s.K[0, 0], s.K[1, 1], s.K[0, 2], s.K[1, 2])
    r = ImageToCloudPipeline(rigid).register(s.image, s.cloud, k, s.depth, 1000.0, num_hypotheses=1)
    gt, est = s.T_cloud_to_camera, r.transformation
    diff = (s.cloud @ est[:3, :3].T + est[:3, 3]) - (s.cloud @ gt[:3, :3].T + gt[:3, 3])
    rmse = float(np.sqrt((diff ** 2).sum(1).mean()))
    assert rmse < 0.1, rmse
    assert r.num_inliers > 10 and r.reprojection_error_px is not None and r.reprojection_error_px < 10


def test_rgbd_answer_carries_the_rigid_trust_reasons():
    """Depth of one synthetic room against the cloud of another: the rigid calibration says not ok, and why."""
    from models.data.rgbd import TEST_SEEDS, make_rgbd_sample
    from service.pipeline import RegistrationPipeline
    if not (TRAINED / "calibration.json").exists():
        pytest.skip(f"no calibrated model at {TRAINED}")
    a, b = make_rgbd_sample(TEST_SEEDS[3], 320, 240), make_rgbd_sample(TEST_SEEDS[4], 320, 240)
    k = Intrinsics(a.K[0, 0], a.K[1, 1], a.K[0, 2], a.K[1, 2])
    r = ImageToCloudPipeline(RegistrationPipeline.load(TRAINED, threads=1)).register(a.image, b.cloud, k, a.depth,
                                                                                      1000.0)
    assert r.status in ("failed", "uncertain") and r.trust_reasons, (r.status, r.confidence)
    from service.schemas import image_to_cloud_response
    body = image_to_cloud_response(r, "req")
    assert body["trust_reasons"] == r.trust_reasons and body["status"] == r.status


@pytest.mark.skipif(not (TRAINED / "manifest.json").is_file(), reason="trained rigid model not in artifacts/")
def test_visibility_check_runs_only_when_switched_on_and_keeps_a_right_answer():
    """The RGB-D visibility check (off by default: bench/rgbd_visibility.py) checks the rigid answer through the
    rigid pipeline's polish hook; on a view the model registers it keeps the pose within the 0.1 m criterion."""
    from models.data.rgbd import TEST_SEEDS, make_rgbd_sample
    from service.pipeline import RegistrationPipeline
    s = make_rgbd_sample(TEST_SEEDS[2], 320, 240)
    k = Intrinsics(s.K[0, 0], s.K[1, 1], s.K[0, 2], s.K[1, 2])
    pipe = ImageToCloudPipeline(RegistrationPipeline.load(TRAINED, threads=1))
    assert pipe.visibility is False
    off = pipe.register(s.image, s.cloud, k, s.depth, 1000.0, num_hypotheses=1)
    assert off.visibility_shift_m is None and "polish" not in off.timings_ms
    pipe.visibility = True
    on = pipe.register(s.image, s.cloud, k, s.depth, 1000.0, num_hypotheses=1)
    assert on.visibility_shift_m is not None and on.visibility_shift_m >= 0.0 and "polish" in on.timings_ms
    gt, est = s.T_cloud_to_camera, on.transformation
    diff = (s.cloud @ est[:3, :3].T + est[:3, 3]) - (s.cloud @ gt[:3, :3].T + gt[:3, 3])
    assert float(np.sqrt((diff ** 2).sum(1).mean())) < 0.1


def test_rgbd_second_look_is_passed_to_the_rigid_pipeline_only_when_switched_on():
    """ImageToCloudPipeline.second_look (off: bench/rgbd_second_look.py) is what the depth frame's rigid registration
    is asked for; the rigid pipeline's own setting still decides whether a second look exists at all."""
    seen: list[bool] = []

    class Rigid:
        manifest = None

        def register(self, *a, second_look: bool = True, **kw):
            seen.append(second_look)
            raise RuntimeError("stop here")

    pipe = ImageToCloudPipeline.__new__(ImageToCloudPipeline)
    pipe.rigid, pipe.second_look = Rigid(), False
    k = Intrinsics(100.0, 100.0, 16.0, 12.0)
    pts, pix = np.random.default_rng(0).uniform(1, 2, (50, 3)), np.zeros((50, 2))
    img = np.zeros((24, 32, 3), np.uint8)
    for switch in (False, True):
        pipe.second_look = switch
        with pytest.raises(RuntimeError, match="stop here"):
            pipe._lifted_register(img, pts, k, pts, pix, None, 0, 3, True, None, lambda *a: None, None, {}, 0.0, None)
    assert seen == [False, True]


def test_grid_shifts_give_each_plan_its_own_patch_centres(sample):
    """pose.grid_shifts: one backbone pass per patch-grid offset; each plan carries the patch centres of its
    grid (offset by the shift, in the uploaded image's pixels), and the unshifted grid is the default."""
    from service.pipeline.image_to_cloud import I2CModel
    m = I2CModel.load(GOLDEN_I2C, 1)
    pipe = ImageToCloudPipeline(None, m)
    assert m.pose_cfg["grid_shifts"] == [[0, 0]]
    w, h = sample.image.shape[1], sample.image.shape[0]
    one = pipe.matching_plans(sample.image, sample.cloud, None, 1, 0, 1, lambda *a: None, {})
    m.pose_cfg = {**m.pose_cfg, "grid_shifts": [[0, 0], [4, 4]]}
    ms: dict[str, float] = {}
    two = pipe.matching_plans(sample.image, sample.cloud, None, 1, 0, 1, lambda *a: None, ms)
    assert len(one.plans) == 1 and len(two.plans) == 2 and len(two.plan_pixels) == 2
    np.testing.assert_array_equal(two.plans[0], one.plans[0])          # the unshifted grid is unchanged
    np.testing.assert_allclose(two.plan_pixels[0], one.pixels)
    sx = m.input_size(w, h)[0] / w
    np.testing.assert_allclose(two.plan_pixels[1] - two.plan_pixels[0], 4.0 / sx)
    assert not np.array_equal(two.plans[1], two.plans[0])              # another grid, another plan
    assert ms["backbone"] > 0 and ms["denoise"] > 0
    k = Intrinsics(*(float(v) for v in (sample.K[0, 0], sample.K[1, 1], sample.K[0, 2], sample.K[1, 2])))
    r = pipe._rgb(sample.image, sample.cloud, k, 1, 0, 1, lambda *a: None)
    assert r.num_chains == 2 and r.transformation.shape == (4, 4)


@pytest.mark.parametrize("shifts", [[], [[0]], [[0, 0], [9, 0]], "0,0", [[0, True]], [[0, float("nan")]], None])
def test_a_malformed_grid_shift_is_a_contract_error(shifts):
    from service.errors import ModelContractError
    from service.pipeline.image_to_cloud import grid_shifts
    with pytest.raises(ModelContractError, match="grid_shifts"):
        grid_shifts(shifts, 8)
    assert grid_shifts([[0, 0], [4, -4.5]], 8) == [(0.0, 0.0), (4.0, -4.5)]


@pytest.mark.parametrize("route", ["rgbd", "matching"])
def test_the_same_request_gives_the_same_answer(client, sample, route):
    """A repeated request (same seed) is answered identically, with and without the depth map."""
    kw = {"depth": False, "rgb_route": "matching", "num_steps": 2} if route == "matching" else {}
    a, b = (post(client, sample, num_hypotheses=2, seed=3, **kw) for _ in range(2))
    assert a.status_code == b.status_code == 200, a.text
    ja, jb = a.json(), b.json()
    assert ja["route"] == route
    np.testing.assert_array_equal(ja["transformation"], jb["transformation"])
    np.testing.assert_array_equal(ja["correspondences"], jb["correspondences"])
    assert ja.get("status") == jb.get("status") and ja["num_inliers"] == jb["num_inliers"]
