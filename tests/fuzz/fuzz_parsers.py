"""Coverage-guided fuzzing of one parser target (tests/fuzz/targets.py).

    python -m tests.fuzz.fuzz_parsers TARGET [--seconds N | --runs N] [--engine auto|atheris|mutation]
                                      [--work DIR] [--artifacts DIR] [--stats FILE]

Engines:
  atheris   libFuzzer via atheris (``pip install atheris``), the service's and laspy's Python code
            instrumented for coverage; seeds from tests/fuzz/corpus/TARGET (read only), new corpus entries go
            to --work (a temporary folder by default), crashes to --artifacts as ``TARGET-crash-<sha1>``.
  mutation  the fallback when atheris does not install: byte-level mutations (flips, interesting integers,
            insert / delete / splice / truncate) of the corpus, with line-arc coverage of the parser modules
            from ``sys.settrace`` deciding which inputs join the corpus.  About 10x slower per input.
The exit status is 0 when no crash was found; --stats writes a JSON summary (inputs run, corpus size,
coverage, crashes) for bench/reliability.py.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import struct
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Callable

HERE = Path(__file__).resolve().parent
CORPUS = HERE / "corpus"


def have_atheris() -> bool:
    try:
        import atheris  # noqa: F401
    except ImportError:
        return False
    return True


def seeds(target: str) -> list[bytes]:
    d = CORPUS / target
    return [p.read_bytes() for p in sorted(d.iterdir()) if p.is_file()] if d.is_dir() else []


# ------------------------------------------------------------------------------------------------------------
# atheris
# ------------------------------------------------------------------------------------------------------------


def run_atheris(target: str, args: argparse.Namespace) -> None:
    import atheris

    include = ["service", "laspy"] if target == "las" else ["service"]
    with atheris.instrument_imports(include=include):
        from tests.fuzz import targets
        fn = targets.make_target(target)
        if target == "las":
            import laspy  # noqa: F401 - instrumented import
    targets.disable_safety_net()

    def one_input(data: bytes) -> None:
        fn(bytes(data))

    work = Path(args.work or tempfile.mkdtemp(prefix=f"fuzz-{target}-"))
    work.mkdir(parents=True, exist_ok=True)
    art = Path(args.artifacts)
    art.mkdir(parents=True, exist_ok=True)
    argv = [sys.argv[0], f"-artifact_prefix={art}/{target}-", f"-rss_limit_mb={args.rss_limit_mb}",
            f"-timeout={args.timeout}", "-print_final_stats=1", f"-max_len={args.max_len}"]
    argv.append(f"-max_total_time={args.seconds}" if args.runs is None else f"-runs={args.runs}")
    argv += [str(work)] + ([str(CORPUS / target)] if (CORPUS / target).is_dir() else [])
    atheris.Setup(argv, one_input)
    atheris.Fuzz()                                          # does not return: libFuzzer exits the process


# ------------------------------------------------------------------------------------------------------------
# fallback: mutation + settrace coverage
# ------------------------------------------------------------------------------------------------------------

_INTERESTING = [0, 1, 2, 3, 7, 8, 16, 32, 64, 100, 127, 128, 255, 256, 1000, 1024, 4096, 65535, 65536,
                2**31 - 1, 2**31, 2**32 - 1, 2**63 - 1]
_TOKENS = [b"\n", b" ", b"-", b"e", b"nan", b"inf", b"end_header\n", b"element vertex ", b"property float x\n",
           b"property list uchar int ", b"format ascii 1.0\n", b"format binary_big_endian 1.0\n", b"DATA ",
           b"binary_compressed", b"POINTS ", b"COUNT ", b"SIZE 8", b"TYPE U", b"WIDTH ", b"\x1f\x8b", b"PK\x03\x04",
           b"\x93NUMPY", b"LASF", b"'shape': (", b"'descr': '", b"[", b"]", b",", b"1e308", b"999999999999"]


def mutate(data: bytes, corpus: list[bytes], rng: random.Random) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 6)):
        op = rng.randrange(9)
        pos = rng.randrange(len(b) + 1)
        if op == 0 and b:
            b[min(pos, len(b) - 1)] ^= 1 << rng.randrange(8)
        elif op == 1 and b:
            b[min(pos, len(b) - 1)] = rng.randrange(256)
        elif op == 2:
            b[pos:pos] = rng.choice(_TOKENS)
        elif op == 3 and b:
            del b[pos:pos + rng.randint(1, 32)]
        elif op == 4:
            fmt = rng.choice(["<I", ">I", "<Q", "<H", "<i", "<d"])
            v = rng.choice(_INTERESTING)
            try:
                packed = struct.pack(fmt, v)
            except struct.error:
                packed = struct.pack(fmt, 0)
            b[pos:pos + len(packed)] = packed
        elif op == 5:
            b[pos:pos] = str(rng.choice(_INTERESTING)).encode()
        elif op == 6 and corpus:                            # splice with another corpus entry
            other = rng.choice(corpus)
            cut = rng.randrange(len(other) + 1)
            b = b[:pos] + other[cut:cut + rng.randint(1, 256)]
        elif op == 7 and b:
            del b[pos:]
        elif op == 8 and b:
            start = rng.randrange(len(b))
            b[pos:pos] = b[start:start + rng.randint(1, 64)]
    return bytes(b[:65536])


class ArcTracer:
    """Line arcs (file, previous line, line) executed in ``files``: the fallback's coverage signal."""

    def __init__(self, files: set[str]) -> None:
        self.files = files
        self.arcs: set[tuple[str, int, int]] = set()

    def __call__(self, frame, event, arg):  # global trace function
        if frame.f_code.co_filename not in self.files:
            return None
        prev = [frame.f_lineno]
        fname = frame.f_code.co_filename

        def local(fr, ev, a):
            if ev == "line":
                self.arcs.add((fname, prev[0], fr.f_lineno))
                prev[0] = fr.f_lineno
            return local
        return local

    def run(self, fn: Callable[[bytes], None], data: bytes) -> tuple[set, BaseException | None]:
        before = set(self.arcs)
        self.arcs = set()
        err: BaseException | None = None
        sys.settrace(self)
        try:
            fn(data)
        except Exception as e:  # noqa: BLE001 - a finding
            err = e
        finally:
            sys.settrace(None)
        new = self.arcs - before
        self.arcs |= before
        return new, err


def run_mutation(target: str, args: argparse.Namespace) -> dict:
    from tests.fuzz import targets

    fn = targets.make_target(target)
    targets.disable_safety_net()
    import service.pipeline.parse as parse_mod

    files = {parse_mod.__file__}
    if target == "las":
        try:
            import laspy
            files |= {str(p) for p in Path(laspy.__file__).parent.rglob("*.py")}
        except ImportError:
            pass
    tracer = ArcTracer(files)
    rng = random.Random(args.seed)
    corpus = seeds(target) or [b""]
    for s in list(corpus):
        tracer.run(fn, s)
    art = Path(args.artifacts)
    crashes: list[dict] = []
    t_end = time.monotonic() + (args.seconds if args.runs is None else 1e9)
    runs = 0
    while time.monotonic() < t_end and (args.runs is None or runs < args.runs):
        data = mutate(rng.choice(corpus), corpus, rng)
        runs += 1
        new, err = tracer.run(fn, data)
        if err is not None:
            digest = hashlib.sha1(data).hexdigest()
            if len(crashes) < 20:
                art.mkdir(parents=True, exist_ok=True)
                (art / f"{target}-crash-{digest}").write_bytes(data)
                crashes.append({"input": f"{target}-crash-{digest}", "error": f"{type(err).__name__}: {err}"[:300],
                                "traceback": "".join(traceback.format_exception(err))[-1500:]})
        elif new and len(corpus) < 2000:
            corpus.append(data)
            if args.work:
                Path(args.work).mkdir(parents=True, exist_ok=True)
                (Path(args.work) / hashlib.sha1(data).hexdigest()).write_bytes(data)
    return {"engine": "mutation", "target": target, "runs": runs, "corpus": len(corpus), "coverage_arcs":
            len(tracer.arcs), "crashes": crashes}


def main(argv: list[str] | None = None) -> int:
    from tests.fuzz.targets import TARGETS

    ap = argparse.ArgumentParser(prog="python -m tests.fuzz.fuzz_parsers", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("target", choices=TARGETS)
    ap.add_argument("--seconds", type=int, default=30)
    ap.add_argument("--runs", type=int, default=None, help="stop after this many inputs instead of --seconds")
    ap.add_argument("--engine", choices=["auto", "atheris", "mutation"], default="auto")
    ap.add_argument("--work", help="where new corpus entries go (default: a temporary folder)")
    ap.add_argument("--artifacts", default=str(Path(tempfile.gettempdir()) / "diffreg-fuzz-artifacts"))
    ap.add_argument("--stats", help="write a JSON summary here (mutation engine; atheris prints libFuzzer stats)")
    ap.add_argument("--rss-limit-mb", type=int, default=3072)
    ap.add_argument("--timeout", type=int, default=20, help="seconds per input before it counts as a hang")
    ap.add_argument("--max-len", type=int, default=65536)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    engine = args.engine
    if engine == "auto":
        engine = "atheris" if have_atheris() else "mutation"
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if engine == "atheris":
        run_atheris(args.target, args)
        return 0                                            # not reached
    out = run_mutation(args.target, args)
    print(json.dumps({k: v for k, v in out.items() if k != "crashes"} | {"crashes": len(out["crashes"])}))
    if args.stats:
        Path(args.stats).write_text(json.dumps(out, indent=1))
    return 1 if out["crashes"] else 0


if __name__ == "__main__":
    sys.exit(main())
