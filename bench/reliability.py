"""Reliability run: API fuzzing, parser fuzzing, fault injection and a loopback mini load, in one report.

    python bench/reliability.py --quick                       # ~2 min: a smoke run of every part
    python bench/reliability.py                               # the long run (see --help for the knobs)
    python bench/reliability.py --skip fuzz,faults            # only some parts

Parts (each bounded in requests and time, all traffic to 127.0.0.1 or in process):
  api     schemathesis against the app's /openapi.json over ASGI on the golden tiny model
          (tests/property/api_fuzz.py): coverage phase, generated positive / negative cases, valid
          registrations and job round trips, repeated with new seeds until --api-requests were sent.
  fuzz    each parser target of tests/fuzz for --fuzz-seconds (atheris / libFuzzer when installed, else the
          mutation engine with settrace coverage), seeds from tests/fuzz/corpus, crashes saved under
          bench/results/fuzz-artifacts/.
  faults  tests/test_faults.py (broken model dirs, SIGTERM / SIGKILL of real servers, nginx in front of a
          dying replica, read-only / full file systems), outcome per injected fault.
  load    a real ``python -m service`` process, --load-requests registrations from --load-clients threads,
          its RSS sampled every 0.25 s (leak check: RSS growth over the second half of the run).
Writes bench/results/reliability.json and prints a markdown table.  Exit status 1 when a 5xx, an uncaught
exception, a schema failure, a fuzz crash or a failed fault test was found.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "bench" / "results"
PARTS = ("api", "fuzz", "faults", "load")


def log(msg: str) -> None:
    print(f"[reliability {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------------------------
# api
# ------------------------------------------------------------------------------------------------------------


def run_api(target_requests: int, examples: int, valid: int, budget_s: float) -> dict[str, Any]:
    from tests.property.api_fuzz import FuzzStats, fuzz_api
    from tests.property.conftest import reset_fp_env, subnormals_flushed

    total = FuzzStats()
    runs: list[dict[str, Any]] = []
    t0 = time.monotonic()
    seed = 1
    while total.requests < target_requests and time.monotonic() - t0 < budget_s:
        if subnormals_flushed():
            reset_fp_env()                       # onnxruntime leaves flush-to-zero on; hypothesis needs subnormals
        left = budget_s - (time.monotonic() - t0)
        s = fuzz_api(max_examples=examples, valid=valid, coverage=seed == 1, seed=seed, time_budget_s=left)
        runs.append({"seed": seed, "requests": s.requests, "elapsed_s": round(s.elapsed_s, 1), "five_xx": s.five_xx})
        log(f"api run {seed}: {s.requests} requests in {s.elapsed_s:.0f} s, 5xx {s.five_xx}, "
            f"failures {len(s.failures)}; total {total.requests + s.requests}/{target_requests}")
        _merge(total, s)
        seed += 1
    total.elapsed_s = time.monotonic() - t0
    out = total.summary()
    out["runs"] = runs
    out["target_requests"] = target_requests
    return out


def _merge(into: Any, s: Any) -> None:
    into.requests += s.requests
    for name in ("by_status", "by_operation", "by_phase", "by_phase_status", "known"):
        getattr(into, name).update(getattr(s, name))
    for name in ("server_errors", "failures", "uncaught"):
        bucket = getattr(into, name)
        keys = {b["key"]: b for b in bucket}
        for item in getattr(s, name):
            if item["key"] in keys:
                keys[item["key"]]["count"] += item["count"]
            elif len(bucket) < into.max_kept:
                bucket.append(dict(item))
    into.skipped += s.skipped


# ------------------------------------------------------------------------------------------------------------
# fuzz
# ------------------------------------------------------------------------------------------------------------

_LF_STATS = re.compile(r"^stat::(\w+):\s+(\d+)", re.M)
_LF_DONE = re.compile(r"#(\d+)\s+DONE\s+cov: (\d+) ft: (\d+) corp: (\d+)")


def run_fuzz(targets: list[str], seconds: int, engine: str, artifacts: Path) -> dict[str, Any]:
    from tests.fuzz.fuzz_parsers import have_atheris

    artifacts.mkdir(parents=True, exist_ok=True)
    used = engine if engine != "auto" else ("atheris" if have_atheris() else "mutation")
    out: dict[str, Any] = {"engine": used, "seconds_per_target": seconds, "targets": {}}
    for t in targets:
        before = set(artifacts.glob(f"{t}-*"))
        with tempfile.TemporaryDirectory(prefix=f"fuzz-{t}-") as work:
            stats_file = Path(work) / "stats.json"
            cmd = [sys.executable, "-m", "tests.fuzz.fuzz_parsers", t, "--seconds", str(seconds), "--engine", used,
                   "--work", str(Path(work) / "corpus"), "--artifacts", str(artifacts), "--stats", str(stats_file)]
            log(f"fuzz {t}: {used}, {seconds} s")
            t0 = time.monotonic()
            r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=seconds * 3 + 120,
                               env={**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"})
            res: dict[str, Any] = {"rc": r.returncode, "elapsed_s": round(time.monotonic() - t0, 1)}
            if used == "atheris":
                st = {k: int(v) for k, v in _LF_STATS.findall(r.stderr)}
                done = _LF_DONE.findall(r.stderr)
                res.update(inputs=st.get("number_of_executed_units"), exec_per_s=st.get("average_exec_per_sec"),
                           new_units=st.get("new_units_added"), peak_rss_mb=st.get("peak_rss_mb"))
                if done:
                    res.update(coverage=int(done[-1][1]), features=int(done[-1][2]), corpus=int(done[-1][3]))
            elif stats_file.exists():
                st = json.loads(stats_file.read_text())
                res.update(inputs=st["runs"], coverage=st["coverage_arcs"], corpus=st["corpus"])
        new = sorted(set(artifacts.glob(f"{t}-*")) - before)
        res["crashes"] = [p.name for p in new]
        if r.returncode != 0 or new:
            res["tail"] = r.stderr[-3000:]
        out["targets"][t] = res
    out["inputs_total"] = sum(v.get("inputs") or 0 for v in out["targets"].values())
    out["crashes_total"] = sum(len(v["crashes"]) + (v["rc"] != 0 and not v["crashes"]) for v in out["targets"].values())
    return out


# ------------------------------------------------------------------------------------------------------------
# faults
# ------------------------------------------------------------------------------------------------------------


def run_faults(quick: bool) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="faults-") as d:
        junit = Path(d) / "faults.xml"
        cmd = [sys.executable, "-m", "pytest", "tests/test_faults.py", "-q", "-p", "no:cacheprovider", "-rA",
               f"--junitxml={junit}"]
        if quick:
            cmd += ["-k", "not nginx and not sigterm and not sigkill"]
        log(f"faults: {' '.join(cmd[3:])}")
        t0 = time.monotonic()
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1800,
                           env={**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"})
        faults = []
        if junit.exists():
            for case in ET.parse(junit).getroot().iter("testcase"):
                outcome, msg = "passed", ""
                for tag in ("failure", "error", "skipped"):
                    el = case.find(tag)
                    if el is not None:
                        outcome = tag if tag != "skipped" else ("xfailed" if (el.get("type") or "") ==
                                                                 "pytest.xfail" else "skipped")
                        msg = (el.get("message") or "")[:400]
                faults.append({"fault": case.get("name"), "outcome": outcome, "time_s": float(case.get("time", 0)),
                               **({"message": msg} if msg else {})})
    counts: dict[str, int] = {}
    for f in faults:
        counts[f["outcome"]] = counts.get(f["outcome"], 0) + 1
    return {"injected": len(faults), "outcomes": counts, "rc": r.returncode,
            "elapsed_s": round(time.monotonic() - t0, 1), "faults": faults,
            **({"tail": r.stdout[-3000:]} if r.returncode not in (0,) else {})}


# ------------------------------------------------------------------------------------------------------------
# load
# ------------------------------------------------------------------------------------------------------------


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def run_load(requests: int, clients: int) -> dict[str, Any]:
    import numpy as np

    from tests.conftest import GOLDEN
    from tests.property import formats as F
    from tests.test_faults import Server, http, multipart

    case = np.load(GOLDEN / "case_000.npz")
    src, ref = case["src"], case["ref"]
    json_body = {"source": src.tolist(), "target": ref.tolist(), "num_steps": 2, "num_hypotheses": 1}
    mp_body, mp_type = multipart({"source": ("s.ply", F.ply_bytes(src)), "target": ("t.xyz.gz",
                                  F.gzip_bytes(F.text_bytes(ref)))}, {"num_steps": "2", "num_hypotheses": "1"})
    with tempfile.TemporaryDirectory(prefix="load-") as d:
        srv = Server(Path(d) / "svc.log", env={"DIFFREG_MAX_QUEUE": str(max(4, clients))})
        srv.start()
        samples: list[tuple[float, float]] = []
        stop = threading.Event()
        statuses: dict[str, int] = {}
        lat: list[float] = []
        errors: list[str] = []
        lock = threading.Lock()
        counter = iter(range(requests))
        try:
            srv.wait_ready()
            t0 = time.monotonic()

            def sampler() -> None:
                while not stop.is_set():
                    v = rss_mb(srv.proc.pid)
                    if v is not None:
                        samples.append((round(time.monotonic() - t0, 2), round(v, 1)))
                    stop.wait(0.25)

            def client() -> None:
                while True:
                    with lock:
                        k = next(counter, None)
                    if k is None:
                        return
                    t1 = time.monotonic()
                    try:
                        if k % 3 == 2:
                            st, _ = http("POST", srv.url("/register"), mp_body, headers={"content-type": mp_type})
                        elif k % 10 == 9:
                            st, _ = http("GET", srv.url("/models"))
                        else:
                            st, _ = http("POST", srv.url("/register"), json_body)
                    except OSError as e:
                        st = 0
                        with lock:
                            errors.append(repr(e)[:200])
                    with lock:
                        statuses[str(st)] = statuses.get(str(st), 0) + 1
                        lat.append(time.monotonic() - t1)

            th_s = threading.Thread(target=sampler, daemon=True)
            th_s.start()
            workers = [threading.Thread(target=client) for _ in range(clients)]
            log(f"load: {requests} requests from {clients} clients")
            for w in workers:
                w.start()
            for w in workers:
                w.join()
            elapsed = time.monotonic() - t0
            time.sleep(0.5)
            stop.set()
            th_s.join(5)
        finally:
            stop.set()
            rc = srv.stop()
    rss = [v for _, v in samples]
    half = len(rss) // 2
    q = np.percentile(lat, [50, 95, 99]).round(3).tolist() if lat else [None] * 3
    return {"requests": requests, "clients": clients, "elapsed_s": round(elapsed, 1),
            "throughput_rps": round(len(lat) / elapsed, 1) if elapsed else None, "statuses": statuses,
            "connection_errors": errors[:10], "latency_s": {"p50": q[0], "p95": q[1], "p99": q[2]},
            "rss_mb": {"start": rss[0] if rss else None, "max": max(rss) if rss else None,
                       "end": rss[-1] if rss else None,
                       "second_half_growth": round(max(rss[half:]) - max(rss[:half]), 1) if half else None},
            "memory_samples": samples, "server_exit": rc}


# ------------------------------------------------------------------------------------------------------------
# report
# ------------------------------------------------------------------------------------------------------------


def markdown(res: dict[str, Any]) -> str:
    rows = ["| part | what | result |", "| --- | --- | --- |"]
    if "api" in res:
        a = res["api"]
        rows.append(f"| api fuzz | requests sent (target {a['target_requests']}) | {a['requests']} in {a['elapsed_s']} s |")
        rows.append(f"| api fuzz | 5xx / uncaught exceptions / schema failures | {a['five_xx']} / "
                    f"{a['uncaught_exceptions']} / {a['unknown_failures']} |")
        rows.append(f"| api fuzz | statuses | {', '.join(f'{k}: {v}' for k, v in a['by_status'].items())} |")
        for k, v in a["known_issues"].items():
            rows.append(f"| api fuzz | known issue `{k}` | {v['count']} answers |")
    if "fuzz" in res:
        f = res["fuzz"]
        for t, v in f["targets"].items():
            cov = f"cov {v.get('coverage')}" + (f", ft {v['features']}" if v.get("features") else "")
            rows.append(f"| parser fuzz ({f['engine']}) | `{t}`: inputs, coverage, crashes | {v.get('inputs')}, "
                        f"{cov}, {len(v['crashes'])}{' (rc ' + str(v['rc']) + ')' if v['rc'] else ''} |")
        rows.append(f"| parser fuzz | inputs fuzzed in all | {f['inputs_total']} |")
    if "faults" in res:
        fl = res["faults"]
        rows.append(f"| faults | injected: outcomes | {fl['injected']}: "
                    f"{', '.join(f'{k} {v}' for k, v in sorted(fl['outcomes'].items()))} |")
        for x in fl["faults"]:
            if x["outcome"] not in ("passed",):
                rows.append(f"| faults | `{x['fault']}` | {x['outcome']}: {x.get('message', '')[:120]} |")
    if "load" in res:
        lo = res["load"]
        rows.append(f"| load | {lo['requests']} requests, {lo['clients']} clients | {lo['throughput_rps']} req/s, "
                    f"p50 {lo['latency_s']['p50']} s, p95 {lo['latency_s']['p95']} s, statuses {lo['statuses']} |")
        r = lo["rss_mb"]
        rows.append(f"| load | RSS MB start / max / end, growth in 2nd half | {r['start']} / {r['max']} / {r['end']}, "
                    f"{r['second_half_growth']} ({len(lo['memory_samples'])} samples) |")
    rows.append(f"| all | verdict | {'FAIL' if res['problems'] else 'ok'} ({res['elapsed_s']} s) |")
    return "\n".join(rows)


def problems(res: dict[str, Any]) -> list[str]:
    out = []
    a = res.get("api")
    if a and (a["five_xx"] or a["uncaught_exceptions"] or a["unknown_failures"]):
        out.append(f"api: {a['five_xx']} 5xx, {a['uncaught_exceptions']} uncaught, {a['unknown_failures']} failures")
    f = res.get("fuzz")
    if f and f["crashes_total"]:
        out.append(f"fuzz: {f['crashes_total']} crashing targets/inputs")
    fl = res.get("faults")
    if fl and (fl["outcomes"].get("failure") or fl["outcomes"].get("error") or fl["rc"] not in (0,)):
        out.append(f"faults: {fl['outcomes']}")
    lo = res.get("load")
    if lo and (any(int(k) >= 500 or int(k) == 0 for k in lo["statuses"])):
        out.append(f"load: statuses {lo['statuses']}")
    return out


def main(argv: list[str] | None = None) -> int:
    from tests.fuzz.targets import TARGETS

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small numbers everywhere (a smoke run, ~2 min)")
    ap.add_argument("--api-requests", type=int, default=10_000, help="API requests to send in all (default 10000)")
    ap.add_argument("--api-examples", type=int, default=300, help="generated cases per operation, mode and run")
    ap.add_argument("--api-valid", type=int, default=100, help="valid registrations per run")
    ap.add_argument("--api-budget-s", type=float, default=3600, help="stop the API part after this long")
    ap.add_argument("--fuzz-seconds", type=int, default=180, help="seconds per parser target")
    ap.add_argument("--fuzz-engine", choices=["auto", "atheris", "mutation"], default="auto")
    ap.add_argument("--targets", default=",".join(TARGETS), help="comma-separated parser targets")
    ap.add_argument("--load-requests", type=int, default=300)
    ap.add_argument("--load-clients", type=int, default=4)
    ap.add_argument("--skip", default="", help=f"comma-separated parts to skip: {','.join(PARTS)}")
    ap.add_argument("--out", default=str(RESULTS / "reliability.json"))
    args = ap.parse_args(argv)
    if args.quick:
        args.api_requests, args.api_examples, args.api_valid = min(args.api_requests, 400), 10, 6
        args.fuzz_seconds = min(args.fuzz_seconds, 3)
        args.load_requests = min(args.load_requests, 40)
    skip = {s for s in args.skip.split(",") if s}
    t0 = time.monotonic()
    res: dict[str, Any] = {"started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "quick": args.quick,
                           "host": {"python": platform.python_version(), "machine": platform.machine(),
                                    "cpus": os.cpu_count()},
                           "args": {k: v for k, v in vars(args).items() if k != "out"}}
    if "api" not in skip:
        res["api"] = run_api(args.api_requests, args.api_examples, args.api_valid, args.api_budget_s)
    if "fuzz" not in skip:
        res["fuzz"] = run_fuzz([t for t in args.targets.split(",") if t], args.fuzz_seconds, args.fuzz_engine,
                               Path(args.out).parent / "fuzz-artifacts")
    if "faults" not in skip:
        res["faults"] = run_faults(args.quick)
    if "load" not in skip:
        res["load"] = run_load(args.load_requests, args.load_clients)
    res["elapsed_s"] = round(time.monotonic() - t0, 1)
    res["problems"] = problems(res)
    res["summary"] = {
        "inputs_fuzzed": (res.get("fuzz") or {}).get("inputs_total", 0),
        "requests_sent": (res.get("api") or {}).get("requests", 0) + (res.get("load") or {}).get("requests", 0),
        "five_xx": (res.get("api") or {}).get("five_xx", 0) + sum(
            v for k, v in ((res.get("load") or {}).get("statuses") or {}).items() if int(k) >= 500),
        "uncaught_exceptions": (res.get("api") or {}).get("uncaught_exceptions", 0),
        "fuzz_crashes": (res.get("fuzz") or {}).get("crashes_total", 0),
        "faults_injected": (res.get("faults") or {}).get("injected", 0),
        "fault_outcomes": (res.get("faults") or {}).get("outcomes", {}),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1, default=str))
    print(markdown(res))
    print(f"\nwrote {out}")
    return 1 if res["problems"] else 0


if __name__ == "__main__":
    sys.exit(main())
