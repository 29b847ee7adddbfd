"""The committed trained model on real 3DMatch pairs (../shared/data/real; skipped when absent).

The done-criterion of the rigid slice: pair_1_to_0 registers within 15 deg / 0.3 m, also after the source is
moved by a random rotation and up to 2 m of translation (the real pairs start nearly aligned)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from service.pipeline import RegistrationPipeline
from service.pipeline.parse import parse_cloud
from service.pipeline.pose import apply_transform, rotation_error_deg
from tests.conftest import TRAINED, random_rigid

pytestmark = pytest.mark.realdata

@pytest.fixture(scope="module")
def pipe():
    if not (TRAINED / "manifest.json").exists():
        pytest.skip(f"no trained artifacts at {TRAINED}")
    return RegistrationPipeline.load(TRAINED, threads=2)


@pytest.fixture(scope="module")
def pair(real_dir):
    d = real_dir / "3dmatch_redkitchen"
    p = json.loads((d / "pairs.json").read_text())["pairs"][0]
    assert p["name"] == "pair_1_to_0"
    src = parse_cloud((d / p["source"]).read_bytes(), p["source"])
    ref = parse_cloud((d / p["target"]).read_bytes(), p["target"])
    return src, ref, np.asarray(p["T_source_to_target"])


def check(est, gt):
    rre = rotation_error_deg(est[:3, :3], gt[:3, :3])
    rte = float(np.linalg.norm(est[:3, 3] - gt[:3, 3]))
    assert rre < 15 and rte < 0.3, f"RRE {rre:.2f} deg, RTE {rte:.3f} m"


def test_real_pair_registers(pipe, pair):
    src, ref, gt = pair
    check(pipe.register(src, ref).transformation, gt)


# the service default (3 DDIM chains): one chain alone failed on 2 of 20 motions (seeds 11 and 26 among them)
@pytest.mark.parametrize("seed", [11, 12, 13, 26])
def test_real_pair_registers_after_random_motion(pipe, pair, seed):
    src, ref, gt = pair
    m = random_rigid(np.random.default_rng(seed), max_t=2.0)
    check(pipe.register(apply_transform(m, src), ref).transformation, gt @ np.linalg.inv(m))


def test_real_pair_far_from_origin(pipe, pair):
    """UTM-sized coordinates on both clouds: same answer as at the origin (re-centring in float64)."""
    src, ref, gt = pair
    off = np.array([500000.0, 4000000.0, 100.0])
    a = pipe.register(src, ref).transformation
    b = pipe.register(src + off, ref + off).transformation
    assert rotation_error_deg(b[:3, :3], a[:3, :3]) < 0.01
    # compare what users see, the moved points: a 1e-9 rad rotation difference (ICP tolerance) already shifts
    # the translation *column* by mm at a 4e6 m lever arm, yet moves no point of the cloud by more than nm
    moved_big = apply_transform(b, src + off)
    moved = apply_transform(a, src) + off
    assert np.abs(moved_big - moved).max() < 1e-3
