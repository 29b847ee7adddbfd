"""Loopback load test: 4x more concurrent clients than the server admits; rejections, latency, memory.

    python bench/load.py                                  # -> bench/results/load.json, bench/results/load.png
    python bench/load.py --requests 200 --model trained   # the committed model (slower)

A real server process (``python -m service``) on 127.0.0.1 with DIFFREG_MAX_CONCURRENCY=C and
DIFFREG_MAX_QUEUE=Q admits C + Q requests at once; ``--clients`` (default 4 (C + Q)) threads send the same
registration back to back until ``--requests`` have been answered. Rejected requests (429/503) are retried
after ``--backoff`` seconds, like a client honouring Retry-After would (shortened to keep the run short). Recorded:
status counts, latency of admitted (200) and rejected responses (p50/p90/p99), and the server's RSS
(/proc/<pid>/status VmRSS) sampled every second.
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import machine, write_results  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def wait_ready(url: str, proc: subprocess.Popen, timeout: float = 60) -> None:
    import httpx
    t_end = time.time() + timeout
    while time.time() < t_end:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}")
        try:
            if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise TimeoutError("server not ready")


def payload(model: str) -> dict[str, Any]:
    if model == "golden":
        case = np.load(ROOT / "tests" / "golden" / "tiny" / "case_000.npz")
        return {"source": case["src"].tolist(), "target": case["ref"].tolist()}
    from models.data.synthetic import TEST_SEEDS, make_scene_fragments, sample_pairs
    seed = TEST_SEEDS.start
    p = sample_pairs(make_scene_fragments(seed), np.random.default_rng(seed), 1, min_overlap=0.5, scene_seed=seed)[0]
    rng = np.random.default_rng(0)
    s = p.src[rng.choice(len(p.src), min(len(p.src), 30000), replace=False)]
    r = p.ref[rng.choice(len(p.ref), min(len(p.ref), 30000), replace=False)]
    return {"source": s.round(4).tolist(), "target": r.round(4).tolist()}


def pct(v: list[float], q: float) -> float | None:
    return float(np.percentile(v, q)) if v else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", choices=("golden", "trained"), default="golden")
    ap.add_argument("--requests", type=int, default=1000, help="answered (200) requests to collect")
    ap.add_argument("--concurrency", type=int, default=1)
    ap.add_argument("--queue", type=int, default=1)
    ap.add_argument("--clients", type=int, default=None, help="default 4 x (concurrency + queue)")
    ap.add_argument("--threads", type=int, default=1, help="DIFFREG_ORT_THREADS")
    ap.add_argument("--backoff", type=float, default=0.2, help="client pause after a 429/503 (s)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "load.json")
    args = ap.parse_args()
    import httpx

    clients = args.clients or 4 * (args.concurrency + args.queue)
    model_dir = ROOT / "tests" / "golden" / "tiny"
    if args.model == "trained":
        from service.settings import DEFAULT_MODEL_DIR
        model_dir = DEFAULT_MODEL_DIR
    port = free_port()
    env = {**os.environ, "DIFFREG_MODEL_DIR": str(model_dir), "DIFFREG_MAX_CONCURRENCY": str(args.concurrency),
           "DIFFREG_MAX_QUEUE": str(args.queue), "DIFFREG_ORT_THREADS": str(args.threads),
           "DIFFREG_LOG_LEVEL": "warning", "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(port)],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc)
        body = json.dumps(payload(args.model)).encode()
        headers = {"content-type": "application/json"}
        with httpx.Client(timeout=120) as c:                      # warm-up
            c.post(url + "/register", content=body, headers=headers).raise_for_status()
        lock = threading.Lock()
        ok_lat: list[float] = []
        rej_lat: list[float] = []
        codes: dict[str, int] = {}
        done = threading.Event()
        mem: list[tuple[float, float, int]] = []
        t_start = time.perf_counter()

        def client() -> None:
            with httpx.Client(timeout=120) as c:
                while not done.is_set():
                    t0 = time.perf_counter()
                    try:
                        r = c.post(url + "/register", content=body, headers=headers)
                        code = str(r.status_code)
                    except httpx.HTTPError as e:
                        code = type(e).__name__
                    dt = time.perf_counter() - t0
                    with lock:
                        codes[code] = codes.get(code, 0) + 1
                        if code == "200":
                            ok_lat.append(dt)
                            if len(ok_lat) >= args.requests:
                                done.set()
                        elif code in ("429", "503"):
                            rej_lat.append(dt)
                    if code != "200":
                        time.sleep(args.backoff)

        def sampler() -> None:
            while not done.is_set():
                with lock:
                    n = len(ok_lat)
                mem.append((round(time.perf_counter() - t_start, 2), round(rss_mb(proc.pid), 1), n))
                time.sleep(1.0)

        ths = [threading.Thread(target=client) for _ in range(clients)] + [threading.Thread(target=sampler)]
        for t in ths:
            t.start()
        last = -1
        while not done.wait(5):
            with lock:
                n = len(ok_lat)
            if n != last:
                print(f"  {n}/{args.requests} answered, codes {codes}, RSS {rss_mb(proc.pid):.0f} MB", flush=True)
                last = n
        for t in ths:
            t.join()
        wall = time.perf_counter() - t_start
    finally:
        proc.terminate()
        proc.wait(30)
    rss = [m[1] for m in mem]
    tenth = max(1, len(rss) // 10)
    p50, p99 = pct(ok_lat, 50), pct(ok_lat, 99)
    res = {
        "setup": {"model": args.model, "model_dir": str(model_dir.relative_to(ROOT)), "clients": clients,
                  "max_concurrency": args.concurrency, "max_queue": args.queue, "ort_threads": args.threads,
                  "client_backoff_s": args.backoff,
                  "requests_answered": len(ok_lat), "wall_s": round(wall, 1),
                  "machine": machine(),
                  "command": "python bench/load.py " + " ".join(sys.argv[1:])},
        "status_counts": codes,
        "admitted_latency_s": {"p50": p50, "p90": pct(ok_lat, 90), "p99": p99, "max": max(ok_lat) if ok_lat else None},
        "p99_over_p50": (p99 / p50) if p50 else None,
        "rejected_latency_s": {"p50": pct(rej_lat, 50), "p99": pct(rej_lat, 99), "count": len(rej_lat)},
        "throughput_rps": round(len(ok_lat) / wall, 2),
        "rss_mb": {"first_10pct_mean": float(np.mean(rss[:tenth])) if rss else None,
                   "last_10pct_mean": float(np.mean(rss[-tenth:])) if rss else None,
                   "max": max(rss) if rss else None, "samples": mem},
        "server_5xx_other_than_503": sum(v for k, v in codes.items() if k.startswith("5") and k != "503"),
    }
    write_results(res, args.out, plot)
    print(json.dumps({k: v for k, v in res.items() if k != "rss_mb"}, indent=1))
    print("rss", {k: v for k, v in res["rss_mb"].items() if k != "samples"})
    print(f"wrote {args.out}")


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    s = res["rss_mb"]["samples"]
    if not s:
        return
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot([m[2] for m in s], [m[1] for m in s], "-")
    ax.set_xlabel("requests answered")
    ax.set_ylabel("server RSS (MB)")
    ax.set_ylim(0, max(m[1] for m in s) * 1.2)
    ax.set_title(f"RSS under load ({res['setup']['clients']} clients, limit "
                 f"{res['setup']['max_concurrency']}+{res['setup']['max_queue']})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
