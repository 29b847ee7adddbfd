"""Shared fixtures: rng, paths to the committed golden tiny model and the real data, an HTTP client."""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden" / "tiny"
GOLDEN_NONRIGID = ROOT / "tests" / "golden" / "tiny-nonrigid"
GOLDEN_DEPTH = ROOT / "tests" / "golden" / "tiny-depth"      # python export/export_depth.py --tiny-random
REAL = (ROOT.parent / "shared" / "data" / "real").resolve()
TRAINED = ROOT / "artifacts" / "diffreg-pc2pc-0.2.0"
TRAINED_NONRIGID = ROOT / "artifacts" / "diffreg-nonrigid-0.1.1"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def golden_dir() -> Path:
    return GOLDEN


@pytest.fixture(scope="session")
def real_dir() -> Path:
    if not (REAL / "3dmatch_redkitchen" / "pairs.json").exists():
        pytest.skip(f"real evaluation data not found at {REAL} (it lives in ../shared/data/real, never in this repo)")
    return REAL


def random_rigid(rng: np.random.Generator, max_t: float = 2.0) -> np.ndarray:
    """A uniformly random rotation and a translation of up to max_t metres: -> (4, 4)."""
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    t = rng.uniform(-1, 1, 3)
    t *= rng.uniform(0, max_t) / max(np.linalg.norm(t), 1e-9)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = r, t
    return out


def poll_job(client: object, location: str, attempts: int = 200, interval: float = 0.05) -> dict:
    """GET a /jobs location until the job is succeeded or failed (or ``attempts`` polls): its last JSON."""
    import time
    for _ in range(attempts):
        v = client.get(location).json()  # type: ignore[attr-defined]
        if v["status"] in ("succeeded", "failed"):
            break
        time.sleep(interval)
    return v


def make_client(model_dir: Path, **overrides: object) -> "Iterator[object]":
    from fastapi.testclient import TestClient

    from service.main import create_app
    from service.settings import Settings

    if model_dir == GOLDEN:                     # the golden rigid model comes with the golden non-rigid and depth ones
        overrides.setdefault("nonrigid_model_dir", GOLDEN_NONRIGID)
        overrides.setdefault("depth_model_dir", GOLDEN_DEPTH)
    app = create_app(Settings(model_dir=model_dir, **overrides))
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


@pytest.fixture(scope="module")
def client() -> Iterator[object]:
    yield from make_client(GOLDEN, min_points=10)
