"""Property tests of the numerics: Procrustes / batched Kabsch give rotations (orthonormal, det +1) for any
finite input, degenerate ones included, and recover a rigid motion exactly on clean data; the diffusion
schedule is monotone; the DDIM step is consistent with its own parametrisation; the golden tiny denoiser's
x0_pred is a sub-doubly-stochastic plan (there is no NumPy Sinkhorn in the service: the ONNX graph runs it).
"""
from __future__ import annotations

import json
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from models.schedule import alpha_bar_schedule
from models.schedule import inference_timesteps as train_timesteps
from service.pipeline.ddim import DdimSchedule, ddim_step, inference_timesteps, rigid_noise
from service.pipeline.pose import batched_kabsch, weighted_procrustes
from tests.conftest import GOLDEN

SCALE = max(1, int(os.environ.get("DIFFREG_PROPERTY_SCALE", "1")))


def bounded(n: int) -> settings:
    return settings(max_examples=n * SCALE, deadline=None, database=None, derandomize=SCALE == 1,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


def assert_rotation(r: np.ndarray, atol: float = 1e-9) -> None:
    assert r.shape[-2:] == (3, 3) and np.isfinite(r).all()
    eye = np.broadcast_to(np.eye(3), r.shape)
    np.testing.assert_allclose(np.swapaxes(r, -1, -2) @ r, eye, atol=atol)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=atol)


coord = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)
weight = st.one_of(st.just(0.0), st.floats(0, 1e6, allow_nan=False))


@st.composite
def clouds(draw, min_k: int = 1, max_k: int = 40):
    """Random clouds, often degenerate: all points equal, collinear, coplanar, tiny or huge extents."""
    k = draw(st.integers(min_k, max_k))
    kind = draw(st.sampled_from(["general", "same", "collinear", "coplanar", "tiny", "huge"]))
    if kind == "general":
        return draw(hnp.arrays(np.float64, (k, 3), elements=coord))
    p0 = np.array(draw(st.tuples(coord, coord, coord)))
    if kind == "same":
        return np.tile(p0, (k, 1))
    s = draw(hnp.arrays(np.float64, (k, 2), elements=st.floats(-10, 10)))
    d1, d2 = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.1, -1.0])
    if kind == "collinear":
        return p0 + s[:, :1] * d1
    if kind == "coplanar":
        return p0 + s[:, :1] * d1 + s[:, 1:] * d2
    scale = 1e-9 if kind == "tiny" else 1e7
    return p0 + scale * draw(hnp.arrays(np.float64, (k, 3), elements=st.floats(-1, 1)))


def random_rotation(q: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(q)
    assume(n > 1e-3)
    w, x, y, z = q / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


quaternions = hnp.arrays(np.float64, 4, elements=st.floats(-1, 1))
translations = hnp.arrays(np.float64, 3, elements=st.floats(-100, 100))


# ------------------------------------------------------------------------------------------------------------
# Procrustes / Kabsch
# ------------------------------------------------------------------------------------------------------------


@bounded(300)
@given(src=clouds(), data=st.data())
@example(src=np.zeros((1, 3)), data=None)
@example(src=np.zeros((3, 3)), data=None)
def test_weighted_procrustes_always_gives_a_rotation(src, data):
    k = len(src)
    if data is None:
        ref, w = np.zeros_like(src), None
    else:
        ref = data.draw(st.one_of(clouds(min_k=k, max_k=k), st.just(-src), st.just(src[::-1].copy())))
        w = data.draw(st.one_of(st.none(), hnp.arrays(np.float64, k, elements=weight)))
    t = weighted_procrustes(src, ref, w)
    assert t.shape == (4, 4) and np.isfinite(t).all()
    np.testing.assert_array_equal(t[3], [0, 0, 0, 1])
    assert_rotation(t[:3, :3])


@bounded(200)
@given(h=st.integers(1, 8), data=st.data())
def test_batched_kabsch_always_gives_rotations(h, data):
    src = np.stack([data.draw(clouds(min_k=3, max_k=3)) for _ in range(h)])
    ref = np.stack([data.draw(st.one_of(clouds(min_k=3, max_k=3), st.just(s[::-1].copy()), st.just(-s)))
                    for s in src])
    r, t = batched_kabsch(src, ref)
    assert r.shape == (h, 3, 3) and t.shape == (h, 3) and np.isfinite(t).all()
    assert_rotation(r)


def _well_conditioned(src: np.ndarray) -> bool:
    """Centred points span at least a plane (the rotation is then unique, reflection fix included)."""
    s = np.linalg.svd(src - src.mean(0), compute_uv=False)
    return len(s) >= 2 and s[1] > 1e-3 * max(s[0], 1e-300) and s[1] > 1e-6


@bounded(200)
@given(src=hnp.arrays(np.float64, st.tuples(st.integers(3, 60), st.just(3)), elements=st.floats(-50, 50)),
       q=quaternions, t=translations, use_w=st.booleans(), data=st.data())
def test_procrustes_recovers_a_rigid_motion_exactly(src, q, t, use_w, data):
    assume(_well_conditioned(src))
    r = random_rotation(q)
    ref = src @ r.T + t
    w = data.draw(hnp.arrays(np.float64, len(src), elements=st.floats(0.1, 10))) if use_w else None
    est = weighted_procrustes(src, ref, w)
    np.testing.assert_allclose(est[:3, :3], r, atol=1e-8)
    np.testing.assert_allclose(est[:3, 3], t, atol=1e-7 * (1 + np.abs(src).max()))
    # the batched Kabsch agrees on each 3-point sample that is not degenerate
    idx = data.draw(st.lists(st.integers(0, len(src) - 1), min_size=3, max_size=3, unique=True))
    sample = src[idx]
    assume(_well_conditioned(sample))
    rb, tb = batched_kabsch(sample[None], ref[idx][None])
    np.testing.assert_allclose(rb[0], r, atol=1e-6)
    np.testing.assert_allclose(tb[0], t, atol=1e-5 * (1 + np.abs(src).max()))


# ------------------------------------------------------------------------------------------------------------
# schedule and DDIM
# ------------------------------------------------------------------------------------------------------------


@bounded(100)
@given(T=st.integers(2, 4000), kind=st.sampled_from(["cosine", "linear"]),
       s=st.floats(1e-4, 0.1), b0=st.floats(1e-5, 1e-3), b1=st.floats(1e-3, 0.05))
def test_alpha_bar_is_decreasing_in_0_1(T, kind, s, b0, b1):
    ab = alpha_bar_schedule(T, kind, cosine_s=s, beta_start=b0, beta_end=b1)
    assert ab.shape == (T,) and ab.dtype == np.float64
    assert (ab > 0).all() and (ab <= 1).all()
    assert (np.diff(ab) < 0).all()


@bounded(200)
@given(T=st.integers(2, 5000), data=st.data())
def test_timesteps_strictly_decrease_to_zero(T, data):
    steps = data.draw(st.integers(1, T - 1))
    ts = inference_timesteps(steps, T)
    assert ts.dtype == np.int64 and len(ts) == steps + 1 and ts[0] == T - 1 and ts[-1] == 0
    assert (np.diff(ts) < 0).all()
    np.testing.assert_array_equal(ts, train_timesteps(steps, T))     # the service's copy equals the training one


def test_more_steps_than_timesteps_repeat_timesteps():
    """Documented edge (left alone): S >= T gives repeated timesteps. The service caps S (max_num_steps=100,
    RegisterOptions.num_steps <= 100) far below T=1000, so it cannot happen through the API."""
    ts = inference_timesteps(20, 10)
    assert (np.diff(ts) <= 0).all() and not (np.diff(ts) < 0).all()


@pytest.fixture(scope="module")
def manifest_schedule() -> dict:
    return json.loads((GOLDEN / "manifest.json").read_text())["schedule"]


@bounded(60)
@given(steps=st.one_of(st.none(), st.integers(1, 100)), data=st.data())
def test_manifest_schedule_and_ddim_step(manifest_schedule, steps, data):
    sch = DdimSchedule.from_manifest(manifest_schedule, steps)
    ab = sch.alpha_bar
    assert (ab > 0).all() and (ab <= 1).all() and (np.diff(ab) < 0).all()
    assert (np.diff(sch.timesteps) < 0).all() and sch.timesteps[-1] == 0
    i = data.draw(st.integers(0, sch.num_steps - 1))
    a_t, a_prev = sch.alpha_bar_t(i), sch.alpha_bar_prev(i)
    assert 0 < a_t < a_prev <= 1                                             # denoising moves towards alpha_bar 1
    shape = data.draw(st.tuples(st.integers(1, 6), st.integers(1, 6)))
    x0 = data.draw(hnp.arrays(np.float64, shape, elements=st.floats(0, 1)))
    eps = data.draw(hnp.arrays(np.float64, shape, elements=st.floats(-3, 3)))
    x_t = np.sqrt(a_t) * x0 + np.sqrt(1 - a_t) * eps
    x_prev = ddim_step(sch, i, x_t, x0)
    # eta = 0: the step keeps the implied noise and moves x0's share from a_t to a_prev
    np.testing.assert_allclose(x_prev, np.sqrt(a_prev) * x0 + np.sqrt(1 - a_prev) * eps, atol=1e-9)
    assert np.isfinite(x_prev).all()


@bounded(30)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 50), m=st.integers(1, 50), scale=st.floats(0.1, 5))
def test_rigid_noise_is_bounded_and_seeded(seed, n, m, scale):
    a = rigid_noise(np.random.default_rng(seed), (n, m), scale)
    b = rigid_noise(np.random.default_rng(seed), (n, m), scale)
    np.testing.assert_array_equal(a, b)
    assert a.dtype == np.float32 and (np.abs(a) < scale * (1 + 1e-6)).all()


# ------------------------------------------------------------------------------------------------------------
# the denoiser's Sinkhorn plan (ONNX, golden tiny model)
# ------------------------------------------------------------------------------------------------------------


_ORT = ThreadPoolExecutor(1, thread_name_prefix="ort")   # ORT sets flush-to-zero in the thread that uses it


def on_ort_thread(fn, *args, **kwargs):
    return _ORT.submit(fn, *args, **kwargs).result()


@pytest.fixture(scope="module")
def denoiser_inputs():
    return on_ort_thread(_denoiser_inputs)


def _denoiser_inputs():
    from service.pipeline import RegistrationPipeline, backbone_feed
    from service.pipeline.preprocess import prepare_cloud

    pipe = RegistrationPipeline.load(GOLDEN, threads=1)
    case = np.load(GOLDEN / "case_000.npz")
    pre = pipe.config["preprocess"]
    src = prepare_cloud(case["src"] - case["src"].mean(0), pre)
    ref = prepare_cloud(case["ref"] - case["ref"].mean(0), pre)
    bb = pipe.backbone.run(**backbone_feed(src, ref))
    feats = {"src_feats": bb["src_feats"], "ref_feats": bb["ref_feats"], "src_points_c": src.points_c,
             "ref_points_c": ref.points_c}
    return pipe, feats, (len(src.points_c), len(ref.points_c))


@bounded(15)
@given(seed=st.integers(0, 2**32 - 1), t=st.integers(0, 999), scale=st.sampled_from([0.0, 0.5, 1.5, 10.0]),
       shift=st.sampled_from([0.0, -50.0, 1e3]))
def test_denoiser_x0_pred_is_sub_doubly_stochastic(denoiser_inputs, seed, t, scale, shift):
    """A Sinkhorn plan with a dustbin: entries in [0, 1], every row and column sums to at most 1."""
    pipe, feats, shape = denoiser_inputs
    x_t = rigid_noise(np.random.default_rng(seed), shape, scale) + np.float32(shift)
    out = on_ort_thread(pipe.denoiser.run, x_t=x_t, t=np.array([t], dtype=pipe.denoiser.dtype("t")), **feats)
    p = out["x0_pred"].astype(np.float64)
    assert p.shape == shape and np.isfinite(p).all()
    tol = 1e-4
    assert p.min() >= -tol and p.max() <= 1 + tol
    assert p.sum(1).max() <= 1 + tol and p.sum(0).max() <= 1 + tol
    w = out["warp_src_to_ref"].astype(np.float64)
    assert w.shape == (4, 4) and np.isfinite(w).all()
    assert_rotation(w[:3, :3], atol=1e-4)
