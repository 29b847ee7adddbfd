"""``diffreg register SOURCE TARGET [--out result.json]``: the service pipeline in-process, no server.

    diffreg register scan_a.ply scan_b.ply --out result.json
    diffreg register a.pcd b.pcd --hypotheses 5 --num-steps 10 --seed 1
    diffreg models                                   # the loaded model's manifest metadata

The JSON written is the same document POST /register answers. Exit status: 0 ok, 2 bad input (the message
says why), 3 the model folder is unusable.
"""
from __future__ import annotations

import argparse
import json
import sys
import uuid
from pathlib import Path
from typing import Any

from service.errors import DiffRegError, ModelContractError
from service.settings import Settings

MODES = ("rigid", "nonrigid")


def _load(model_dir: str | None, threads: int | None, mode: str = "rigid") -> Any:
    from service.pipeline import RegistrationPipeline
    from service.pipeline.nonrigid import NonRigidPipeline
    s = Settings()
    if mode == "nonrigid":
        return NonRigidPipeline.load(Path(model_dir) if model_dir else s.nonrigid_model_dir, threads or s.ort_threads)
    return RegistrationPipeline.load(Path(model_dir) if model_dir else s.model_dir, threads or s.ort_threads)


def cmd_register(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from service.pipeline.parse import parse_cloud
    from service.schemas import nonrigid_response, register_response

    s = Settings()
    clouds = []
    for name, path in (("source", args.source), ("target", args.target)):
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"{name}: no such file {path}")
        clouds.append(parse_cloud(p.read_bytes(), p.name, field=name, max_points=s.max_points, min_points=s.min_points))
    pipe = _load(args.model_dir, args.threads, args.mode)
    bar = tqdm(total=1, desc="register", unit="step", disable=args.quiet, file=sys.stderr, dynamic_ncols=True)

    def progress(stage: str, done: int, total: int) -> None:
        if stage == "denoise" and total:
            bar.total = total
            bar.n = done
        bar.set_postfix_str(stage)
        bar.refresh()

    model = {"name": pipe.manifest.model_name, "version": pipe.manifest.version}
    rid = f"cli-{uuid.uuid4().hex[:12]}"
    try:
        if args.mode == "nonrigid":
            result = pipe.register(clouds[0], clouds[1], num_steps=args.num_steps, seed=args.seed, progress=progress)
            doc = nonrigid_response(result, model, rid)
        else:
            result = pipe.register(clouds[0], clouds[1], num_steps=args.num_steps, seed=args.seed,
                                   voxel_size=args.voxel_size, refine=not args.no_refine,
                                   num_hypotheses=args.hypotheses or s.default_hypotheses, progress=progress)
            doc = register_response(result, model, rid, args.return_steps)
    finally:
        bar.close()
    text = json.dumps(doc, indent=1)
    if args.out:
        Path(args.out).write_text(text + "\n")
        t = doc["transformation"]
        quality = (f"fitness {doc['fitness']:.3f}, ambiguity {doc['ambiguity']:.2f}" if args.mode == "rigid" else
                   f"{doc['num_correspondences']} correspondences, flow supported {doc['flow_supported_ratio']:.2f}")
        print(f"wrote {args.out}: {quality}, "
              f"{doc['timings_ms']['total']:.0f} ms; transformation rows:", file=sys.stderr)
        for row in t:
            print("  " + " ".join(f"{v: .6f}" for v in row), file=sys.stderr)
    else:
        print(text)
    return 0


def cmd_models(args: argparse.Namespace) -> int:
    print(json.dumps(_load(args.model_dir, 1).info(), indent=1))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="diffreg", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", help="model folder (default: DIFFREG_MODEL_DIR or the committed artifacts)")
    ap.add_argument("--threads", type=int, help="onnxruntime threads (default: DIFFREG_ORT_THREADS)")
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("register", help="register SOURCE onto TARGET; print or write the JSON result")
    r.add_argument("source")
    r.add_argument("target")
    r.add_argument("--mode", choices=MODES, default="rigid")
    r.add_argument("--out", help="write the JSON here instead of stdout")
    r.add_argument("--num-steps", type=int, help="DDIM steps (default: the model's)")
    r.add_argument("--hypotheses", type=int, help="DDIM chains (default: DIFFREG_DEFAULT_HYPOTHESES)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--voxel-size", type=float)
    r.add_argument("--no-refine", action="store_true", help="skip ICP")
    r.add_argument("--return-steps", action="store_true", help="include the pose at every DDIM step")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(fn=cmd_register)
    m = sub.add_parser("models", help="print the model's manifest metadata")
    m.set_defaults(fn=cmd_models)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.fn(args))
    except (DiffRegError, FileNotFoundError) as e:
        print(f"diffreg: error: {getattr(e, 'detail', e)}", file=sys.stderr)
        return 2
    except ModelContractError as e:
        print(f"diffreg: model error: {e}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
