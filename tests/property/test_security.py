"""Security: the optional API key (service/security.py), CORS only when configured, and hostile uploads
(pickled NPY, gzip bombs, path-like multipart filenames) through the HTTP API."""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.security import ApiKeyMiddleware, key_matches, presented_key
from tests.conftest import GOLDEN, make_client
from tests.property import formats as F
from tests.service.test_api import is_problem, ply_bytes

KEY = "s3cr3t-key-for-tests"


@pytest.fixture(scope="module")
def clouds():
    case = np.load(GOLDEN / "case_000.npz")
    return case["src"], case["ref"]


@pytest.fixture(scope="module")
def keyed():
    yield from make_client(GOLDEN, min_points=10, api_key=KEY, log_level="warning")


@pytest.fixture(scope="module")
def open_client():
    yield from make_client(GOLDEN, min_points=10, log_level="warning")


def small_json(clouds) -> dict:
    src, ref = clouds
    return {"source": src[::4].tolist(), "target": ref[::4].tolist(), "num_steps": 1, "num_hypotheses": 1}


# ------------------------------------------------------------------------------------------------------------
# API key
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method,path", [("get", "/models"), ("get", "/metrics"), ("get", "/openapi.json"),
                                         ("post", "/register"), ("post", "/jobs"), ("get", "/jobs/abc"),
                                         ("delete", "/jobs/abc"), ("get", "/nope")])
def test_key_required_when_set(keyed, method, path):
    body = is_problem(getattr(keyed, method)(path), 401)
    assert "missing API key" in body["detail"] and body["type"].endswith("/unauthorized")
    r = getattr(keyed, method)(path, headers={"Authorization": "Bearer wrong"})
    assert is_problem(r, 401)["detail"] == "invalid API key"
    assert r.headers["www-authenticate"].startswith("Bearer")


def test_right_key_in_either_header(keyed, clouds):
    for headers in ({"Authorization": f"Bearer {KEY}"}, {"authorization": f"bearer   {KEY} "}, {"X-API-Key": KEY}):
        assert keyed.get("/models", headers=headers).status_code == 200
    r = keyed.post("/register", json=small_json(clouds), headers={"X-API-Key": KEY})
    assert r.status_code == 200, r.text
    assert keyed.get("/nope", headers={"X-API-Key": KEY}).status_code == 404        # authenticated, then routed


def test_wrong_scheme_or_empty_key_is_401(keyed):
    for headers in ({"Authorization": f"Basic {KEY}"}, {"Authorization": "Bearer "}, {"X-API-Key": ""},
                    {"Authorization": KEY}, {"X-API-Key": KEY + "x"}, {"X-API-Key": KEY[:-1]}):
        is_problem(keyed.get("/models", headers=headers), 401)


def test_health_endpoints_stay_open(keyed):
    assert keyed.get("/healthz").json() == {"status": "ok"}
    assert keyed.get("/readyz").json()["status"] == "ready"


def test_401_keeps_the_request_id_and_is_counted(keyed):
    r = keyed.get("/models", headers={"X-Request-ID": "rid-401"})
    assert is_problem(r, 401)["request_id"] == "rid-401" and r.headers["x-request-id"] == "rid-401"
    metrics = keyed.get("/metrics", headers={"X-API-Key": KEY}).text
    assert 'status="401"' in metrics


def test_no_key_by_default(open_client):
    assert open_client.get("/models").status_code == 200
    assert open_client.get("/metrics").status_code == 200


def test_empty_configured_key_leaves_auth_off(golden_dir):
    for c in make_client(golden_dir, api_key="   "):
        assert c.get("/models").status_code == 200
    with pytest.raises(ValueError):
        ApiKeyMiddleware(lambda *a: None, api_key="")


def test_key_from_the_environment(golden_dir, monkeypatch):
    monkeypatch.setenv("DIFFREG_API_KEY", KEY)
    monkeypatch.setenv("DIFFREG_CORS_ORIGINS", '["https://app.example"]')
    from service.settings import Settings

    s = Settings(model_dir=golden_dir)
    assert s.api_key == KEY and s.cors_origins == ["https://app.example"]


def test_compare_is_constant_time_shaped():
    """compare_digest over fixed-size digests: equal-length and different-length wrong keys take the same path."""
    assert key_matches(KEY, KEY) and not key_matches(None, KEY) and not key_matches("", KEY)
    assert not key_matches(KEY + "x", KEY) and not key_matches(KEY[:1], KEY)
    import service.security as sec

    src = Path(sec.__file__).read_text()
    assert "hmac.compare_digest" in src and "== self._key" not in src


@settings(max_examples=150, deadline=None, database=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(value=st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126), max_size=60),
       header=st.sampled_from(["Authorization", "X-API-Key"]))
def test_any_wrong_header_value_is_401_never_500(keyed, value, header):
    given_key = presented_key(_headers(header, value))
    r = keyed.get("/models", headers={header: value})
    if given_key == KEY:
        assert r.status_code == 200
    else:
        is_problem(r, 401)


def _headers(name: str, value: str):
    from starlette.datastructures import Headers

    return Headers(raw=[(name.lower().encode(), value.encode())])


# ------------------------------------------------------------------------------------------------------------
# CORS
# ------------------------------------------------------------------------------------------------------------


def test_no_cors_headers_by_default(open_client):
    r = open_client.get("/healthz", headers={"Origin": "https://evil.example"})
    assert not any(h.startswith("access-control-") for h in r.headers)
    pre = open_client.options("/register", headers={"Origin": "https://evil.example",
                                                    "Access-Control-Request-Method": "POST"})
    assert not any(h.startswith("access-control-") for h in pre.headers)


def test_cors_only_for_configured_origins(golden_dir):
    for c in make_client(golden_dir, cors_origins=["https://app.example"], api_key=KEY):
        pre = c.options("/register", headers={"Origin": "https://app.example", "Access-Control-Request-Method": "POST",
                                              "Access-Control-Request-Headers": "authorization,content-type"})
        assert pre.status_code == 200 and pre.headers["access-control-allow-origin"] == "https://app.example"
        assert "authorization" in pre.headers["access-control-allow-headers"].lower()
        r = c.get("/models", headers={"Origin": "https://app.example"})                   # 401, readable by the page
        assert r.status_code == 401 and r.headers["access-control-allow-origin"] == "https://app.example"
        ok = c.get("/models", headers={"Origin": "https://app.example", "X-API-Key": KEY})
        assert ok.status_code == 200 and "x-request-id" in ok.headers["access-control-expose-headers"].lower()
        other = c.get("/healthz", headers={"Origin": "https://evil.example"})
        assert "access-control-allow-origin" not in other.headers


# ------------------------------------------------------------------------------------------------------------
# hostile uploads through the API
# ------------------------------------------------------------------------------------------------------------


def test_pickled_npy_upload_is_422_and_never_unpickled(open_client, clouds, tmp_path):
    class Boom:
        def __reduce__(self):
            return (os.system, (f"touch {tmp_path / 'pwned'}",))

    evil = F.npy_bytes(np.array([Boom()] * 3, dtype=object), allow_pickle=True)
    good = ply_bytes(clouds[1])
    for name in ("s.npy", "s.npz", "s.bin"):
        data = F.zip_with("points.npy", evil) if name.endswith(".npz") else evil
        body = is_problem(open_client.post("/register", files={"source": (name, data), "target": ("t.ply", good)}), 422)
        assert "pickle" in body["detail"]
    assert not (tmp_path / "pwned").exists()


def test_gzip_bomb_upload_is_413_without_inflating_it(golden_dir, clouds):
    """1 GiB of zeros in ~1 MiB of gzip; the service stops at its decompression limit (64 MiB by default)."""
    import tracemalloc

    bomb = F.gzip_bomb(2**30)
    target = ply_bytes(clouds[1])
    for c in make_client(golden_dir, min_points=10, max_points=1000, log_level="warning"):
        tracemalloc.start()                                   # traces the app's threads too
        try:
            t0 = time.perf_counter()
            r = c.post("/register", files={"source": ("s.ply.gz", bomb), "target": ("t.ply", target)})
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        body = is_problem(r, 413)
        assert "decompress" in body["detail"] and "source" in body["detail"]
        assert peak < 300 * 2**20, f"peak {peak / 2**20:.0f} MiB: the bomb was inflated far past the 64 MiB limit"
        assert time.perf_counter() - t0 < 60


@pytest.mark.parametrize("filename", ["../../etc/passwd", "/etc/passwd", "..\\..\\boot.ini", "../../tmp/x.xyz",
                                      "a\x00.xyz", "CON", ".." + "/" * 300 + "x.xyz", "😀.xyz"])
def test_multipart_filenames_never_touch_the_filesystem(open_client, clouds, filename, tmp_path, monkeypatch):
    """Filenames only pick a parser (by extension): nothing is opened, created or followed."""
    import builtins

    opened: list[str] = []
    real_open = builtins.open

    def spy(file, *args, **kwargs):
        opened.append(str(file))
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", spy)
    monkeypatch.setattr(os, "open", lambda *a, **k: pytest.fail(f"os.open{a}"))
    src = F.text_bytes(clouds[0][::2])
    r = open_client.post("/register", files={"source": (filename, src), "target": ("t.ply", ply_bytes(clouds[1]))},
                         data={"num_steps": "1", "num_hypotheses": "1"})
    assert r.status_code in (200, 422), r.text
    assert not [p for p in opened if "passwd" in p or "boot.ini" in p or p.endswith("x.xyz")], opened
