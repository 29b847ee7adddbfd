"""Deployment files: the Dockerfile and compose run the command we test, compose validates, and the same
topology (N service processes behind nginx, configured from docker/nginx.conf) works natively on 127.0.0.1."""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from tests.conftest import GOLDEN, ROOT

yaml = pytest.importorskip("yaml")
SERVE_CMD = ["python", "-m", "service", "--host", "0.0.0.0", "--port", "8000"]
HOST_CORES = 2          # the compose target host (docker/compose.yaml sizing comment)
NON_SETTINGS_ENV = {"OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"}   # allowed besides DIFFREG_ settings


def dockerfile_cmd() -> list[str]:
    text = (ROOT / "docker" / "Dockerfile").read_text()
    m = re.findall(r"^CMD (\[.*\])$", text, re.M)
    assert len(m) == 1, "Dockerfile needs exactly one exec-form CMD"
    return json.loads(m[0])


def _expand(s: str, args: dict[str, str]) -> str:
    return re.sub(r"\$\{(\w+)\}|\$(\w+)", lambda m: args.get(m.group(1) or m.group(2), m.group(0)), s)


def dockerfile_model(env: str = "DIFFREG_MODEL_DIR") -> str:
    """The artifacts folder the image bakes in, from the final stage's ``env`` (ARG defaults expanded)."""
    text = (ROOT / "docker" / "Dockerfile").read_text()
    final = text.split("\nFROM ")[-1]
    args = dict(re.findall(r"^ARG (\w+)=(\S+)$", final, re.M))
    m = re.findall(rf"\b{env}=(\S+)", final)
    assert len(m) == 1, f"the final stage sets {env} once"
    model_dir = _expand(m[0], args)
    assert model_dir.startswith("/app/artifacts/"), model_dir
    return model_dir.removeprefix("/app/artifacts/")


def compose_service() -> dict:
    return yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())["services"]["diffreg"]


def uvicorn_graceful_timeout() -> float | None:
    """timeout_graceful_shutdown that ``python -m service`` passes to uvicorn (None: not bounded there)."""
    m = re.search(r"timeout_graceful_shutdown\s*=\s*([0-9.]+)", (ROOT / "service" / "__main__.py").read_text())
    return float(m.group(1)) if m else None


def duration_s(v: str | int | float) -> float:
    """Compose durations: '40s', '1m30s', '1h', '500ms', or plain seconds."""
    if isinstance(v, (int, float)):
        return float(v)
    parts = re.findall(r"([0-9.]+)(ms|us|h|m|s)", v)
    assert parts and "".join(a + b for a, b in parts) == v, f"bad duration {v!r}"
    unit = {"h": 3600, "m": 60, "s": 1, "ms": 1e-3, "us": 1e-6}
    return sum(float(a) * unit[b] for a, b in parts)


def mem_bytes(v: str | int) -> int:
    """Docker sizes ('3g', '512m', bytes) and Kubernetes quantities ('3Gi', '3G', '512Mi')."""
    if isinstance(v, int):
        return v
    m = re.fullmatch(r"([0-9.]+)\s*([a-zA-Z]*)", str(v).strip())
    assert m, f"bad size {v!r}"
    num, unit = float(m.group(1)), m.group(2)
    docker = {"": 1, "b": 1, "k": 2**10, "kb": 2**10, "m": 2**20, "mb": 2**20, "g": 2**30, "gb": 2**30}
    k8s = {"Ki": 2**10, "Mi": 2**20, "Gi": 2**30, "Ti": 2**40, "K": 10**3, "M": 10**6, "G": 10**9, "T": 10**12}
    mult = k8s.get(unit) or docker.get(unit.lower())
    assert mult, f"bad size unit {v!r}"
    return int(num * mult)


def check_env(env: dict[str, str], monkeypatch: pytest.MonkeyPatch):
    """Every DIFFREG_ variable names a Settings field and the values parse; returns the Settings they give."""
    from service.settings import Settings

    fields = {f"DIFFREG_{name.upper()}" for name in Settings.model_fields}
    unknown = {k for k in env if k.startswith("DIFFREG_")} - fields
    assert not unknown, f"not service settings (typo?): {sorted(unknown)}; known: {sorted(fields)}"
    other = {k for k in env if not k.startswith("DIFFREG_")} - NON_SETTINGS_ENV
    assert not other, f"unexpected environment variables {sorted(other)}"
    for k in list(os.environ):
        if k.startswith("DIFFREG_"):
            monkeypatch.delenv(k)
    for k, v in env.items():
        monkeypatch.setenv(k, str(v))
    return Settings()   # raises on a value out of range


def app_get_paths() -> set[str]:
    """GET routes of the FastAPI app, for probes (creating it does not load the model; that happens at startup)."""
    from service.main import create_app
    from service.settings import Settings

    app = create_app(Settings(model_dir=GOLDEN))
    # the OpenAPI document lists every included route (FastAPI may wrap included routers lazily in app.routes)
    return {path for path, ops in app.openapi()["paths"].items() if "get" in ops}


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
    final = text.split("\nFROM ")[-1]
    args = dict(re.findall(r"^ARG (\w+)=(\S+)$", final, re.M))
    copies = [_expand(line, args).split()[1:] for line in final.splitlines() if line.startswith("COPY ")]
    present = sorted(m.parent.name for m in (ROOT / "artifacts").glob("*/manifest.json"))
    for env in ("DIFFREG_MODEL_DIR", "DIFFREG_NONRIGID_MODEL_DIR", "DIFFREG_I2C_MODEL_DIR"):
        model = dockerfile_model(env)
        assert [f"artifacts/{model}", f"./artifacts/{model}"] in copies, f"the image copies the model {env} names"
        if present:
            assert (ROOT / "artifacts" / model / "manifest.json").exists(), \
                f"docker/Dockerfile bakes in artifacts/{model}, which is not there; artifacts/ has {present}"


def test_dockerignore_keeps_what_the_image_copies():
    ignore = ROOT / "docker" / "Dockerfile.dockerignore"
    if not ignore.exists():
        pytest.skip("no docker/Dockerfile.dockerignore")
    patterns = [ln.strip() for ln in ignore.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    kept = {p[1:].rstrip("/") for p in patterns if p.startswith("!")}
    text = (ROOT / "docker" / "Dockerfile").read_text()
    sources = [w for line in text.splitlines() if line.startswith("COPY ") and "--from=" not in line
               for w in line.split()[1:-1]]
    assert sources
    for src in sources:
        assert src.split("/")[0] in kept, f"COPY {src} but the dockerignore drops it"


def test_compose_sizing_rule(monkeypatch):
    svc = compose_service()
    replicas = svc["deploy"]["replicas"]
    settings = check_env(svc["environment"], monkeypatch)   # defaults fill what compose does not set
    threads, conc = settings.ort_threads, settings.max_concurrency
    limits = svc["deploy"]["resources"]["limits"]
    cpus = float(limits["cpus"])
    assert conc * threads <= cpus, "one replica runs max_concurrency x ORT threads: more than its cpus limit"
    assert replicas * conc * threads <= HOST_CORES, \
        f"replicas x max_concurrency x ORT threads = {replicas * conc * threads} > {HOST_CORES} host cores"
    assert "DIFFREG_ORT_THREADS" in svc["environment"] and "DIFFREG_MAX_CONCURRENCY" in svc["environment"], \
        "set both explicitly: the image default (DIFFREG_ORT_THREADS=2) is for a single container on 2 cores"
    # docker-compose v1 applies only cpus/mem_limit; Compose v2 refuses them when they differ from deploy's
    assert float(svc["cpus"]) == cpus
    assert mem_bytes(svc["mem_limit"]) == mem_bytes(limits["memory"])


def test_compose_healthcheck_and_graceful_stop():
    svc = compose_service()
    probe = " ".join(svc["healthcheck"]["test"])
    assert svc["healthcheck"]["test"][0] in ("CMD", "CMD-SHELL") and "urllib" in probe and "curl" not in probe
    path = re.search(r"http://127\.0\.0\.1:8000(/\w+)", probe).group(1)
    assert path == "/readyz" and path in app_get_paths()
    assert svc["command"][svc["command"].index("--port") + 1] == "8000"
    assert svc.get("stop_signal", "SIGTERM") == "SIGTERM"
    grace = duration_s(svc["stop_grace_period"])
    drain = uvicorn_graceful_timeout()
    assert drain is None or grace > drain, f"stop_grace_period {grace}s must outlast uvicorn's {drain}s drain"
    if svc.get("read_only"):
        assert "/tmp" in [t.split(":")[0] for t in svc.get("tmpfs", [])], "read-only root needs a writable /tmp"
    proxy = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())["services"]["proxy"]
    assert proxy["depends_on"]["diffreg"]["condition"] == "service_healthy"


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


def wait_in_flight(port: int, timeout: float = 20.0) -> None:
    """Until a registration runs in a worker thread (diffreg_in_flight on /metrics); a fixed head start without it."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        try:
            text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=1).read().decode()
        except Exception:
            time.sleep(0.5)
            return
        if re.search(r"^diffreg_in_flight [1-9]", text, re.M):
            return
        time.sleep(0.05)
    raise TimeoutError("the registration never started")


def test_sigterm_drains_in_flight_request(tmp_path):
    """What compose's stop_signal/stop_grace_period and k8s's terminationGracePeriodSeconds rely on: on SIGTERM the
    service stops accepting, finishes the registration it runs, then exits well within the grace period."""
    import numpy as np

    grace = duration_s(compose_service()["stop_grace_period"])
    port = free_port()
    log = tmp_path / "svc.log"
    proc = subprocess.Popen([sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(port)], cwd=ROOT,
                            env={"PATH": "/usr/bin:/bin", "DIFFREG_MODEL_DIR": str(GOLDEN), "DIFFREG_ORT_THREADS": "1",
                                 "DIFFREG_MIN_POINTS": "10"},
                            stdout=subprocess.DEVNULL, stderr=log.open("w"))
    out: dict = {}
    try:
        wait_ready(f"http://127.0.0.1:{port}/readyz")
        case = np.load(GOLDEN / "case_000.npz")
        # a few seconds of work on the tiny golden model, so that it is still running when the signal comes
        body = json.dumps({"source": case["src"].tolist(), "target": case["ref"].tolist(), "num_steps": 100,
                           "num_hypotheses": 8}).encode()

        def call() -> None:
            req = urllib.request.Request(f"http://127.0.0.1:{port}/register", data=body,
                                         headers={"content-type": "application/json"})
            try:
                with urllib.request.urlopen(req, timeout=120) as r:
                    out["status"], out["body"] = r.status, json.loads(r.read())
            except Exception as e:  # noqa: BLE001 - reported below
                out["error"] = repr(e)
            out["t"] = time.time()

        th = threading.Thread(target=call)
        th.start()
        wait_in_flight(port)
        t_sig = time.time()
        proc.send_signal(signal.SIGTERM)
        th.join(120)
        proc.wait(grace)
        t_exit = time.time()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert out.get("status") == 200, \
        f"in-flight request lost on SIGTERM: {out.get('error')}\n{log.read_text()[-2000:]}"
    assert len(out["body"]["transformation"]) == 4
    assert out["t"] > t_sig, "the request finished before the signal; make it longer"
    assert t_exit - t_sig < grace
    assert "Application shutdown complete" in log.read_text()
