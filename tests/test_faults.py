"""Fault injection: broken model directories, signals and crashes of real server processes, a proxy in front
of a dying replica, read-only and full file systems.

Model-dir faults run the app's lifespan in process (the pattern of tests/service/test_api.py
``test_startup_fails_on_contract_mismatch``): the app must never become ready and the error must say why.
Process faults start ``python -m service`` on 127.0.0.1 with the golden tiny model.  As root, file modes do
not stop reads or writes, so those processes run under ``setpriv --bounding-set=-dac_override,
-dac_read_search`` (root without the capabilities that bypass file permissions); the /tmp tests also use a
private mount namespace (``unshare -m``) with a tiny or read-only tmpfs on /tmp.  Each test skips when its
tool (setpriv, unshare, nginx) is not usable here.
"""
from __future__ import annotations

import contextlib
import hashlib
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
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pytest

from service.errors import ModelContractError
from tests.conftest import GOLDEN, ROOT, make_client

DROP_DAC = ["setpriv", "--bounding-set=-dac_override,-dac_read_search"]


# ------------------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def http(method: str, url: str, body: Any = None, timeout: float = 120.0,
         headers: dict[str, str] | None = None) -> tuple[int, bytes]:
    """-> (status, body); raises only for connection-level errors (refused, reset, closed)."""
    data = json.dumps(body).encode() if isinstance(body, (dict, list)) else body
    hdrs = {"content-type": "application/json"} if isinstance(body, (dict, list)) else {}
    req = urllib.request.Request(url, data=data, method=method, headers={**hdrs, **(headers or {})})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def register_body(num_steps: int = 2, num_hypotheses: int = 1, **extra: Any) -> dict[str, Any]:
    case = np.load(GOLDEN / "case_000.npz")
    return {"source": case["src"].tolist(), "target": case["ref"].tolist(), "num_steps": num_steps,
            "num_hypotheses": num_hypotheses, **extra}


def multipart(files: dict[str, tuple[str, bytes]], fields: dict[str, str] | None = None) -> tuple[bytes, str]:
    boundary = "faults" + "7" * 10
    out = b""
    for name, value in (fields or {}).items():
        out += f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}\r\n'.encode()
    for name, (fn, data) in files.items():
        out += (f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; filename="{fn}"\r\n'
                "Content-Type: application/octet-stream\r\n\r\n").encode() + data + b"\r\n"
    return out + f"--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


def drop_dac_works() -> bool:
    if os.geteuid() != 0:
        return False
    if shutil.which("setpriv") is None:
        return False
    import tempfile

    with tempfile.NamedTemporaryFile() as f:                  # mode 000: readable only with CAP_DAC_OVERRIDE
        os.chmod(f.name, 0)
        r = subprocess.run([*DROP_DAC, "cat", f.name], capture_output=True)
    return r.returncode != 0 and b"Permission denied" in r.stderr


def unprivileged_prefix() -> list[str]:
    """A command prefix under which file modes apply: [] for a normal user, setpriv for root; else skip."""
    if os.geteuid() != 0:
        return []
    if not drop_dac_works():
        pytest.skip("running as root and setpriv cannot drop CAP_DAC_OVERRIDE here: file modes would not apply")
    return DROP_DAC


def private_tmp_prefix(setup: str) -> list[str]:
    """``unshare -m`` + a shell that runs ``setup`` (mounts) and execs the rest; skips if not possible."""
    if os.geteuid() != 0 or shutil.which("unshare") is None or not drop_dac_works():
        pytest.skip("needs root with unshare -m and setpriv (private mount namespace)")
    probe = subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c",
                            "mount -t tmpfs -o size=16k tmpfs /tmp"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs in a private mount namespace: {probe.stderr.decode()[:200]}")
    return ["unshare", "-m", "--propagation", "private", "sh", "-c", setup + ' && cd /tmp && exec "$@"', "sh"]


class Server:
    """``python -m service`` on a free loopback port, with stderr in a log file."""

    def __init__(self, log: Path, model_dir: Path = GOLDEN, port: int | None = None, cwd: Path = ROOT,
                 prefix: list[str] | None = None, env: dict[str, str] | None = None) -> None:
        self.port = port or free_port()
        self.log, self.model_dir, self.cwd, self.prefix = log, model_dir, cwd, prefix or []
        self.env = {"PATH": "/usr/bin:/bin", "DIFFREG_MODEL_DIR": str(model_dir), "DIFFREG_ORT_THREADS": "1",
                    "DIFFREG_MIN_POINTS": "10", "PYTHONPATH": str(ROOT), "PYTHONDONTWRITEBYTECODE": "1",
                    "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1", **(env or {})}
        self.proc: subprocess.Popen | None = None

    def start(self) -> "Server":
        cmd = [*self.prefix, sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(self.port)]
        self.proc = subprocess.Popen(cmd, cwd=self.cwd, env=self.env, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=self.log.open("a"))
        return self

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.port}{path}"

    def log_tail(self, n: int = 3000) -> str:
        return self.log.read_text(errors="replace")[-n:] if self.log.exists() else ""

    def wait_ready(self, timeout: float = 60.0) -> None:
        t0 = time.time()
        while time.time() - t0 < timeout:
            assert self.proc is not None
            if self.proc.poll() is not None:
                raise AssertionError(f"server exited with {self.proc.returncode} before ready:\n{self.log_tail()}")
            try:
                if http("GET", self.url("/readyz"), timeout=1)[0] == 200:
                    return
            except OSError:
                pass
            time.sleep(0.2)
        raise TimeoutError(f"not ready in {timeout} s:\n{self.log_tail()}")

    def wait_in_flight(self, timeout: float = 30.0) -> None:
        t0 = time.time()
        while time.time() - t0 < timeout:
            try:
                text = http("GET", self.url("/metrics"), timeout=1)[1].decode()
                if re.search(r"^diffreg_in_flight [1-9]", text, re.M):
                    return
            except OSError:
                pass
            time.sleep(0.05)
        raise TimeoutError("no registration started")

    def in_flight(self) -> bool:
        try:
            text = http("GET", self.url("/metrics"), timeout=1)[1].decode()
        except OSError:
            return False
        return bool(re.search(r"^diffreg_in_flight [1-9]", text, re.M))

    def stop(self, timeout: float = 40.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        return self.proc.returncode


@contextlib.contextmanager
def running(*servers: Server, ready: bool = True) -> Iterator[tuple[Server, ...]]:
    try:
        for s in servers:
            s.start()
        if ready:
            for s in servers:
                s.wait_ready()
        yield servers
    finally:
        for s in servers:
            s.stop()


def copy_model(tmp_path: Path, name: str = "m") -> Path:
    d = tmp_path / name
    shutil.copytree(GOLDEN, d)
    return d


def snapshot(*dirs: Path) -> dict[str, tuple[int, float]]:
    out = {}
    for d in dirs:
        for p in sorted(d.rglob("*")) if d.exists() else []:
            st = p.lstat()
            out[str(p)] = (st.st_size, st.st_mtime)
        if d.exists():
            out[str(d)] = (0, d.stat().st_mtime)
    return out


# ------------------------------------------------------------------------------------------------------------
# broken model directories: the lifespan fails and says why
# ------------------------------------------------------------------------------------------------------------


def _startup_error(model_dir: Path) -> str:
    with pytest.raises(ModelContractError) as ei:
        for _ in make_client(model_dir):
            pytest.fail("the app became ready")
    return str(ei.value)


def _rehash(d: Path, graph: str) -> None:
    m = json.loads((d / "manifest.json").read_text())
    f = d / m["graphs"][graph]["file"]
    m["graphs"][graph]["sha256"] = hashlib.sha256(f.read_bytes()).hexdigest()
    (d / "manifest.json").write_text(json.dumps(m))


def test_missing_graph_file(tmp_path):
    d = copy_model(tmp_path)
    (d / "denoiser.onnx").unlink()
    msg = _startup_error(d)
    assert "denoiser" in msg and "cannot read" in msg and "denoiser.onnx" in msg, msg


def test_corrupted_graph_file_fails_the_hash(tmp_path):
    d = copy_model(tmp_path)
    raw = bytearray((d / "backbone.onnx").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (d / "backbone.onnx").write_bytes(bytes(raw))
    msg = _startup_error(d)
    assert "backbone" in msg and "sha256" in msg and "manifest says" in msg, msg


@pytest.mark.parametrize("how", ["truncated", "garbage", "empty"])
def test_corrupted_graph_with_matching_hash_fails_in_onnxruntime(tmp_path, how):
    """A corrupt file whose hash was (wrongly) re-recorded: onnxruntime refuses it, the app does not start."""
    d = copy_model(tmp_path)
    f = d / "denoiser.onnx"
    raw = f.read_bytes()
    f.write_bytes({"truncated": raw[: len(raw) // 3], "garbage": os.urandom(4096), "empty": b""}[how])
    _rehash(d, "denoiser")
    msg = _startup_error(d)
    assert "denoiser" in msg and ("onnxruntime cannot load" in msg or "inputs" in msg), msg


def test_manifest_hash_mismatch(tmp_path):
    d = copy_model(tmp_path)
    m = json.loads((d / "manifest.json").read_text())
    m["graphs"]["backbone"]["sha256"] = "0" * 64
    (d / "manifest.json").write_text(json.dumps(m))
    msg = _startup_error(d)
    assert "sha256 of backbone.onnx" in msg and "0" * 64 in msg, msg


@pytest.mark.parametrize("content,needle", [(None, "no manifest.json"), (b"{not json", "unreadable manifest"),
                                            (b"[]", "is not a JSON object"), (b"{}", "lacks required key")])
def test_missing_or_corrupt_manifest(tmp_path, content, needle):
    d = copy_model(tmp_path)
    if content is None:
        (d / "manifest.json").unlink()
    else:
        (d / "manifest.json").write_bytes(content)
    try:
        msg = _startup_error(d)
    except TypeError as e:  # pragma: no cover - reported, see test below
        pytest.fail(f"a non-object manifest crashed the loader with {e!r} instead of ModelContractError")
    assert needle in msg, msg


def test_model_dir_is_missing(tmp_path):
    assert "no manifest.json" in _startup_error(tmp_path / "does-not-exist")


def test_unreadable_graph_file_real_process(tmp_path):
    """chmod 000 on a graph: the process exits non-zero without ever answering /readyz 200, and its log says
    which file could not be read and why."""
    prefix = unprivileged_prefix()
    d = copy_model(tmp_path)
    (d / "backbone.onnx").chmod(0)
    srv = Server(tmp_path / "svc.log", model_dir=d, prefix=prefix)
    srv.start()
    try:
        rc = srv.proc.wait(60)
    except subprocess.TimeoutExpired:
        srv.stop()
        pytest.fail(f"server kept running with an unreadable graph:\n{srv.log_tail()}")
    finally:
        (d / "backbone.onnx").chmod(0o644)
    log = srv.log_tail(6000)
    assert rc != 0, log
    assert "Permission denied" in log and "backbone.onnx" in log and "cannot read" in log, log
    assert "Application startup failed" in log, log


def test_unreadable_model_dir_in_process(tmp_path):
    """Without root, chmod 000 applies in process too (as root this is covered by the real-process test)."""
    if os.geteuid() == 0:
        pytest.skip("root reads mode-000 files; see test_unreadable_graph_file_real_process")
    d = copy_model(tmp_path)
    (d / "denoiser.onnx").chmod(0)
    try:
        assert "Permission denied" in _startup_error(d)
    finally:
        (d / "denoiser.onnx").chmod(0o644)


def test_startup_failure_real_process_never_ready(tmp_path):
    d = copy_model(tmp_path)
    (d / "denoiser.onnx").unlink()
    srv = Server(tmp_path / "svc.log", model_dir=d)
    srv.start()
    seen_ready = False
    t0 = time.time()
    while srv.proc.poll() is None and time.time() - t0 < 60:
        with contextlib.suppress(OSError):
            seen_ready |= http("GET", srv.url("/readyz"), timeout=1)[0] == 200
        time.sleep(0.1)
    rc = srv.stop()
    assert not seen_ready and rc not in (None, 0), srv.log_tail()
    assert "denoiser" in srv.log_tail() and "cannot read" in srv.log_tail()


# ------------------------------------------------------------------------------------------------------------
# signals and crashes
# ------------------------------------------------------------------------------------------------------------


def test_sigterm_drains_every_in_flight_request(tmp_path):
    """SIGTERM while one registration runs and two wait in the queue: all three get their 200, new connections
    are refused, the process shuts its app down cleanly and exits.

    Exit status: uvicorn (>= 0.29) re-raises the captured SIGTERM after its graceful shutdown, so the process
    ends 'killed by SIGTERM' (-15 here, 143 in a shell / docker) rather than 0; both count as a clean stop
    here as long as the log shows the completed shutdown."""
    srv = Server(tmp_path / "svc.log")
    body = register_body(num_steps=100, num_hypotheses=4)
    results: list[dict[str, Any]] = [{} for _ in range(3)]

    def call(k: int) -> None:
        try:
            status, raw = http("POST", srv.url("/register"), body, timeout=120)
            results[k].update(status=status, body=json.loads(raw))
        except Exception as e:  # noqa: BLE001 - reported below
            results[k]["error"] = repr(e)
        results[k]["t"] = time.time()

    with running(srv):
        threads = [threading.Thread(target=call, args=(k,)) for k in range(3)]
        threads[0].start()
        srv.wait_in_flight()
        for th in threads[1:]:
            th.start()
        time.sleep(0.5)                                   # the two others are admitted and queued
        t_sig = time.time()
        srv.proc.send_signal(signal.SIGTERM)
        time.sleep(0.3)
        with pytest.raises(OSError):                      # no new connections once shutting down
            http("GET", srv.url("/healthz"), timeout=2)
        for th in threads:
            th.join(120)
        rc = srv.proc.wait(40)
    log = srv.log_tail(8000)
    for k, res in enumerate(results):
        assert res.get("status") == 200, f"request {k} lost on SIGTERM: {res.get('error')}\n{log}"
        assert len(res["body"]["transformation"]) == 4
    assert max(r["t"] for r in results) > t_sig + 0.5, "the requests finished before the signal; make them longer"
    assert "Application shutdown complete" in log, log
    assert rc in (0, -signal.SIGTERM), f"exit status {rc}\n{log}"


def test_sigkill_mid_request_then_restart(tmp_path):
    """A worker killed mid-request: the client gets a connection error (no half answer), a restart on the same
    port serves again."""
    srv = Server(tmp_path / "svc.log")
    out: dict[str, Any] = {}

    def call() -> None:
        try:
            out["status"], _ = http("POST", srv.url("/register"), register_body(100, 8), timeout=60)
        except Exception as e:  # noqa: BLE001 - the expected outcome
            out["error"] = e

    with running(srv):
        th = threading.Thread(target=call)
        th.start()
        srv.wait_in_flight()
        srv.proc.kill()
        th.join(60)
        assert "error" in out and isinstance(out["error"], OSError), out
        srv.proc.wait(10)
        srv.start()
        srv.wait_ready()
        status, raw = http("POST", srv.url("/register"), register_body())
        assert status == 200 and len(json.loads(raw)["transformation"]) == 4


def _nginx() -> str:
    exe = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
    if exe is None:
        pytest.skip("nginx not installed (.ci/run installs it)")
    return exe


def _nginx_conf(tmp_path: Path, ports: list[int], front: int) -> Path:
    """docker/nginx.conf with the upstreams and the listen port rewritten (as tests/test_deploy.py does)."""
    conf = (ROOT / "docker" / "nginx.conf").read_text()
    conf = re.sub(r"^\s*server diffreg:8000.*# UPSTREAMS$",
                  "\n".join(f"    server 127.0.0.1:{p} max_fails=2 fail_timeout=5s;" for p in ports), conf, flags=re.M)
    conf = re.sub(r"listen 8080;", f"listen 127.0.0.1:{front};", conf)
    conf = conf.replace("/tmp/diffreg-nginx", str(tmp_path / "ngx"))
    path = tmp_path / "nginx.conf"
    path.write_text(conf)
    return path


def test_worker_killed_behind_nginx_gives_502_then_recovers(tmp_path):
    nginx = _nginx()
    a, b = Server(tmp_path / "a.log"), Server(tmp_path / "b.log")
    front = free_port()
    conf = _nginx_conf(tmp_path, [a.port, b.port], front)
    ng = None
    out: dict[str, Any] = {}
    with running(a, b):
        try:
            ng = subprocess.Popen([nginx, "-c", str(conf), "-p", str(tmp_path), "-g", "daemon off; user root;"],
                                  stdout=subprocess.DEVNULL, stderr=(tmp_path / "nginx.log").open("w"))
            t0 = time.time()
            while True:
                with contextlib.suppress(OSError):
                    if http("GET", f"http://127.0.0.1:{front}/readyz", timeout=1)[0] == 200:
                        break
                assert time.time() - t0 < 20 and ng.poll() is None, (tmp_path / "nginx.log").read_text()
                time.sleep(0.1)

            def call() -> None:
                try:
                    out["status"], out["body"] = http("POST", f"http://127.0.0.1:{front}/register",
                                                      register_body(100, 8), timeout=60)
                except Exception as e:  # noqa: BLE001 - a connection error is acceptable too
                    out["error"] = e

            th = threading.Thread(target=call)
            th.start()
            t0 = time.time()
            victim = None
            while victim is None and time.time() - t0 < 30:
                victim = next((s for s in (a, b) if s.in_flight()), None)
                time.sleep(0.05)
            assert victim is not None, "no replica started the registration"
            survivor = b if victim is a else a
            victim.proc.kill()
            th.join(60)
            assert out.get("status") == 502 or isinstance(out.get("error"), OSError), out
            victim.proc.wait(10)
            # the survivor keeps serving through the proxy while the victim is down
            status, raw = http("POST", f"http://127.0.0.1:{front}/register", register_body())
            assert status == 200, raw[:500]
            victim.start()
            victim.wait_ready()
            status, _ = http("POST", victim.url("/register"), register_body())
            assert status == 200
            seen = set()
            t0 = time.time()
            while len(seen) < 2 and time.time() - t0 < 30:      # the restarted replica is back in the pool
                req = urllib.request.Request(f"http://127.0.0.1:{front}/readyz")
                with urllib.request.urlopen(req, timeout=5) as r:
                    assert r.status == 200
                    seen.add(r.headers.get("X-Upstream"))
                time.sleep(0.2)
            assert {f"127.0.0.1:{victim.port}", f"127.0.0.1:{survivor.port}"} <= seen, seen
        finally:
            if ng is not None:
                ng.terminate()
                ng.wait(10)


# ------------------------------------------------------------------------------------------------------------
# file systems: read-only model dir, no files written, full or read-only /tmp
# ------------------------------------------------------------------------------------------------------------


def _make_read_only(*paths: Path) -> None:
    for root in paths:
        for p in sorted(root.rglob("*"), reverse=True):
            p.chmod(0o444 if p.is_file() else 0o555)
        root.chmod(0o555)


def _make_writable(*paths: Path) -> None:
    for root in paths:
        root.chmod(0o755)
        for p in root.rglob("*"):
            p.chmod(0o644 if p.is_file() else 0o755)


def _exercise(srv: Server, big: bool = False) -> dict[str, int]:
    """JSON and multipart registrations, a job round trip, the metadata routes: -> status by name."""
    from tests.property import formats as F

    case = np.load(GOLDEN / "case_000.npz")
    out = {"register-json": http("POST", srv.url("/register"), register_body())[0]}
    body, ctype = multipart({"source": ("s.xyz", F.text_bytes(case["src"])), "target": ("t.ply.gz",
                             F.gzip_bytes(F.ply_bytes(case["ref"])))}, {"num_steps": "2", "num_hypotheses": "1"})
    out["register-multipart"] = http("POST", srv.url("/register"), body, headers={"content-type": ctype})[0]
    if big:                                                   # a file part over Starlette's 1 MiB spool size
        src = F.text_bytes(np.tile(case["src"], (8, 1)) + np.repeat(np.arange(8), len(case["src"]))[:, None])
        assert len(src) > 2**20
        body, ctype = multipart({"source": ("s.xyz", src), "target": ("t.ply", F.ply_bytes(case["ref"]))},
                                {"num_steps": "1", "num_hypotheses": "1"})
        status, raw = http("POST", srv.url("/register"), body, headers={"content-type": ctype})
        out["register-multipart-big"] = status
        out["_big_detail"] = raw[:400].decode(errors="replace")          # type: ignore[assignment]
    status, raw = http("POST", srv.url("/jobs"), register_body())
    out["jobs-create"] = status
    if status == 202:
        jid = json.loads(raw)["id"]
        t0 = time.time()
        while time.time() - t0 < 60:
            st, raw = http("GET", srv.url(f"/jobs/{jid}"))
            if json.loads(raw)["status"] in ("succeeded", "failed", "cancelled"):
                break
            time.sleep(0.1)
        out["jobs-get"] = st if json.loads(raw)["status"] == "succeeded" else 0
        out["jobs-delete"] = http("DELETE", srv.url(f"/jobs/{jid}"))[0]
    for path in ("/models", "/metrics", "/openapi.json", "/healthz"):
        out[path] = http("GET", srv.url(path))[0]
    return out


def test_read_only_model_dir_and_no_files_written(tmp_path):
    """The service only reads its model dir and writes nothing: it runs with a read-only model dir, a read-only
    working directory and HOME, and after registrations (JSON, multipart, gzip), a job and the metadata routes
    no file has appeared in any of them nor in its TMPDIR.

    A full disk is therefore not a failure mode of the service for JSON bodies and small uploads: nothing it
    does writes to disk (logs go to stderr, jobs and metrics live in memory, the model is memory-mapped
    read-only by onnxruntime).  The one exception is Starlette's multipart parser, which spools a file part
    over 1 MiB to an unlinked temporary file; see test_full_or_read_only_tmp below."""
    prefix = unprivileged_prefix()
    model = copy_model(tmp_path)
    cwd, home, tmp = tmp_path / "cwd", tmp_path / "home", tmp_path / "tmp"
    for d in (cwd, home, tmp):
        d.mkdir()
    _make_read_only(model, cwd, home)
    if prefix:  # the test itself (root) can still write; the server (no DAC override) cannot
        probe = subprocess.run([*prefix, "sh", "-c", f"touch {model}/x"], capture_output=True)
        assert probe.returncode != 0, "the model dir is writable for the server: the test would prove nothing"
    before = snapshot(model, cwd, home, tmp)
    srv = Server(tmp_path / "svc.log", model_dir=model, cwd=cwd, prefix=prefix,
                 env={"HOME": str(home), "TMPDIR": str(tmp)})
    try:
        with running(srv):
            statuses = _exercise(srv)
    finally:
        _make_writable(model, cwd, home)
    assert set(statuses.values()) <= {200, 202}, (statuses, srv.log_tail())
    assert snapshot(model, cwd, home, tmp) == before, "the service wrote files"
    assert "Traceback" not in srv.log_tail(20000)


@pytest.mark.parametrize("kind", ["read-only", "full"])
def test_full_or_read_only_tmp(tmp_path, kind):
    """/tmp and /var/tmp are a read-only, or a full, tmpfs (a read-only root file system without a tmpfs, or
    a full disk): JSON and multipart registrations, small and big, still answer 200."""
    for p in (ROOT, Path(sys.executable)):
        if str(p.resolve()).startswith(("/tmp/", "/var/tmp/")):
            pytest.skip(f"{p} lives under /tmp, which this test replaces with a tmpfs")
    if kind == "read-only":
        setup = "mount -t tmpfs -o ro,size=16k tmpfs /tmp && mount -t tmpfs -o ro,size=16k tmpfs /var/tmp"
    else:
        setup = ("mount -t tmpfs -o size=16k tmpfs /tmp && mount -t tmpfs -o size=16k tmpfs /var/tmp && "
                 "{ dd if=/dev/zero of=/tmp/fill bs=1k count=64; dd if=/dev/zero of=/var/tmp/fill bs=1k count=64; "
                 "} 2>/dev/null; true")
    prefix = private_tmp_prefix(setup) + DROP_DAC
    srv = Server(tmp_path / "svc.log", prefix=prefix, cwd=ROOT, env={"HOME": "/tmp"})
    with running(srv):
        statuses = _exercise(srv, big=True)
    detail = statuses.pop("_big_detail")
    big = statuses.pop("register-multipart-big")
    assert set(statuses.values()) <= {200, 202}, (statuses, srv.log_tail())
    # fixed: multipart parts are no longer spooled to a temporary file (service/routes.py)
    assert big == 200, f"a multipart file part over 1 MiB needs a writable temp dir -> {big}: {detail[:200]}"
