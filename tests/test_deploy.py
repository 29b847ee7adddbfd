"""Deployment files: the Dockerfile and compose run the command we test, compose validates, and the same
topology (N service processes behind nginx, configured from docker/nginx.conf) works natively on 127.0.0.1."""
from __future__ import annotations

import json
import re
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from tests.conftest import GOLDEN, ROOT

yaml = pytest.importorskip("yaml")
SERVE_CMD = ["python", "-m", "service", "--host", "0.0.0.0", "--port", "8000"]


def dockerfile_cmd() -> list[str]:
    text = (ROOT / "docker" / "Dockerfile").read_text()
    m = re.findall(r"^CMD (\[.*\])$", text, re.M)
    assert len(m) == 1, "Dockerfile needs exactly one exec-form CMD"
    return json.loads(m[0])


def test_image_and_compose_run_the_tested_command():
    compose = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
    assert dockerfile_cmd() == SERVE_CMD
    assert compose["services"]["diffreg"]["command"] == SERVE_CMD
    # `make serve` runs the same module entry point
    make = (ROOT / "Makefile").read_text()
    assert "$(BIN)/python -m service --host $(HOST) --port $(PORT)" in make


def test_dockerfile_is_slim_nonroot_and_torch_free():
    text = (ROOT / "docker" / "Dockerfile").read_text()
    assert "USER diffreg" in text and "HEALTHCHECK" in text and ".[service]" in text
    assert "torch" not in text.replace("no torch", "")
    assert "COPY artifacts/diffreg-pc2pc-0.1.0" in text
    assert (ROOT / "artifacts" / "diffreg-pc2pc-0.1.0" / "manifest.json").exists() or pytest.skip("no artifacts yet")


def test_compose_sizing_rule():
    svc = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())["services"]["diffreg"]
    replicas = svc["deploy"]["replicas"]
    threads = int(svc["environment"]["DIFFREG_ORT_THREADS"])
    cpus = float(svc["deploy"]["resources"]["limits"]["cpus"])
    assert threads <= cpus and replicas * threads <= 2, "replicas x ORT threads must fit the 2-core target host"


def test_compose_config_validates():
    exe = shutil.which("docker-compose")
    cmd = [exe, "-f", "docker/compose.yaml", "config"] if exe else None
    if cmd is None:
        pytest.skip("docker-compose not installed (.ci/run installs it)")
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_ready(url: str, timeout: float = 60.0) -> None:
    t0 = time.time()
    while time.time() - t0 < timeout:
        try:
            if urllib.request.urlopen(url, timeout=1).status == 200:
                return
        except Exception:
            time.sleep(0.2)
    raise TimeoutError(url)


def test_native_topology_behind_nginx(tmp_path):
    nginx = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
    if nginx is None:
        pytest.skip("nginx not installed (.ci/run installs it)")
    ports = [free_port(), free_port()]
    procs = [subprocess.Popen([sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(p)], cwd=ROOT,
                              env={"PATH": "/usr/bin:/bin", "DIFFREG_MODEL_DIR": str(GOLDEN), "DIFFREG_ORT_THREADS": "1",
                                   "DIFFREG_MIN_POINTS": "10"},
                              stdout=subprocess.DEVNULL, stderr=(tmp_path / f"svc{p}.log").open("w")) for p in ports]
    front = free_port()
    conf = (ROOT / "docker" / "nginx.conf").read_text()
    conf = re.sub(r"^\s*server diffreg:8000.*# UPSTREAMS$",
                  "\n".join(f"    server 127.0.0.1:{p} max_fails=2 fail_timeout=5s;" for p in ports), conf, flags=re.M)
    conf = re.sub(r"listen 8080;", f"listen 127.0.0.1:{front};", conf)
    conf = conf.replace("/tmp/diffreg-nginx", str(tmp_path / "ngx"))
    (tmp_path / "nginx.conf").write_text(conf)
    ng = None
    try:
        for p in ports:
            wait_ready(f"http://127.0.0.1:{p}/readyz")
        ng = subprocess.Popen([nginx, "-c", str(tmp_path / "nginx.conf"), "-p", str(tmp_path), "-g", "daemon off; user root;"],  # workers write temp files under tmp_path (0700)
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        wait_ready(f"http://127.0.0.1:{front}/readyz", 20)
        import numpy as np
        case = np.load(GOLDEN / "case_000.npz")
        body = json.dumps({"source": case["src"].tolist(), "target": case["ref"].tolist(), "num_steps": 2}).encode()
        upstreams = set()
        for _ in range(4):
            req = urllib.request.Request(f"http://127.0.0.1:{front}/register", data=body,
                                         headers={"content-type": "application/json", "X-Request-ID": "topo-1"})
            with urllib.request.urlopen(req, timeout=60) as r:
                out = json.loads(r.read())
                assert r.status == 200 and len(out["transformation"]) == 4
                assert out["request_id"] == "topo-1"
                upstreams.add(r.headers["X-Upstream"])
        assert len(upstreams) == 2, f"requests were not spread over both replicas: {upstreams}"
    finally:
        if ng:
            ng.terminate()
            ng.wait(10)
        for pr in procs:
            pr.terminate()
            pr.wait(30)
