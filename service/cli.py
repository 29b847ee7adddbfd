"""``diffreg register SOURCE TARGET [--out result.json]``: the service pipeline in-process, no server.

    diffreg register scan_a.ply scan_b.ply --out result.json
    diffreg register a.pcd b.pcd --hypotheses 5 --num-steps 10 --seed 1
    diffreg register deform_src.ply deform_ref.ply --mode nonrigid --out flow.json
    diffreg register rgb.png cloud.ply --mode image_to_cloud --intrinsics '{"fx": 525, "fy": 525, "cx": 320, "cy": 240}' \
        --depth depth.png --depth-scale 1000        # camera pose of the image in the cloud (T_cloud_to_camera)
    diffreg models                                   # the loaded model's manifest metadata

With ``--mode image_to_cloud`` SOURCE is the image (PNG / JPEG) and TARGET the cloud; ``--model-dir`` is the rigid
model that registers the back-projected depth, the RGB-only models come from DIFFREG_I2C_MODEL_DIR /
DIFFREG_DEPTH_MODEL_DIR as for the server. Coordinates are metres.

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

MODES = ("rigid", "nonrigid", "image_to_cloud")


def _load(model_dir: str | None, threads: int | None, mode: str = "rigid") -> Any:
    from service.pipeline import RegistrationPipeline
    from service.pipeline.image_to_cloud import ImageToCloudPipeline
    from service.pipeline.nonrigid import NonRigidPipeline
    s = Settings()
    if mode == "nonrigid":
        return NonRigidPipeline.load(Path(model_dir) if model_dir else s.nonrigid_model_dir, threads or s.ort_threads)
    rigid = RegistrationPipeline.load(Path(model_dir) if model_dir else s.model_dir, threads or s.ort_threads)
    rigid.one_shot = s.one_shot                                            # DIFFREG_ONE_SHOT, as the server
    rigid.second_look = s.second_look                                      # DIFFREG_SECOND_LOOK, as the server
    if mode == "image_to_cloud":
        return ImageToCloudPipeline.load(rigid, s.i2c_model_dir, threads or s.ort_threads, s.depth_model_dir)
    return rigid


def _read(name: str, path: str | None) -> bytes | None:
    if path is None:
        return None
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{name}: no such file {path}")
    return p.read_bytes()


def _options(args: argparse.Namespace) -> Any:
    """The command line as the request's RegisterOptions: the same fields, ranges, mode rules and messages as
    POST /register."""
    from pydantic import ValidationError

    from service.errors import BadInput
    from service.routes import validation_detail
    from service.schemas import RegisterOptions
    if args.depth is not None and args.mode != "image_to_cloud":
        raise BadInput("--depth: only with --mode image_to_cloud", field="depth")
    intrinsics = None
    if args.intrinsics is not None:
        try:
            intrinsics = json.loads(args.intrinsics)
        except json.JSONDecodeError as e:
            raise BadInput(f"--intrinsics is not JSON: {e}", field="intrinsics") from None
    elif args.mode == "image_to_cloud":
        raise BadInput("--mode image_to_cloud needs --intrinsics '{\"fx\": .., \"fy\": .., \"cx\": .., \"cy\": ..}'",
                       field="intrinsics")
    try:
        return RegisterOptions.model_validate({
            "mode": args.mode, "num_steps": args.num_steps, "seed": args.seed, "num_hypotheses": args.hypotheses,
            "voxel_size": args.voxel_size, "refine": not args.no_refine, "return_steps": args.return_steps,
            "intrinsics": intrinsics, "depth_scale": args.depth_scale, "rgb_route": args.rgb_route})
    except ValidationError as e:
        raise BadInput(validation_detail(e)) from None


def _image_to_cloud(args: argparse.Namespace, s: Settings, progress: Any, rid: str) -> dict[str, Any]:
    """SOURCE = image, TARGET = cloud: decoded and checked as POST /register does, then the same pipeline."""
    from service.routes import decode_i2c, image_to_cloud_call
    from service.schemas import image_to_cloud_response
    opts = _options(args)
    image, cloud = _read("image", args.source), _read("cloud", args.target)
    inp = decode_i2c(image, _read("depth", args.depth), cloud, Path(args.target).name, opts, s,  # type: ignore[arg-type]
                     {"max_points": s.max_points, "min_points": s.min_points})
    call, _, warnings = image_to_cloud_call(_load(args.model_dir, args.threads, "image_to_cloud"), inp, s)
    return image_to_cloud_response(call(progress), rid, warnings)


def _clouds(args: argparse.Namespace, s: Settings, progress: Any, rid: str) -> dict[str, Any]:
    """SOURCE and TARGET clouds, mode rigid or nonrigid: checked and budgeted as POST /register does (a
    ``--hypotheses`` K is kept, no K escalates, limits of DIFFREG_MAX_*), then the same pipeline."""
    from service.pipeline.parse import parse_cloud
    from service.routes import _budget, check_geometry
    from service.schemas import nonrigid_response, register_response
    opts = _options(args)
    clouds = [parse_cloud(_read(name, path), Path(path).name, field=name,  # type: ignore[arg-type]
                          max_points=s.max_points, min_points=s.min_points)
              for name, path in (("source", args.source), ("target", args.target))]
    for name, pts in zip(("source", "target"), clouds):
        check_geometry(pts, name)
    k_hyp, escalate, _ = _budget(opts, s)
    pipe = _load(args.model_dir, args.threads, args.mode)
    model = {"name": pipe.manifest.model_name, "version": pipe.manifest.version}
    if args.mode == "nonrigid":
        result = pipe.register(clouds[0], clouds[1], num_steps=opts.num_steps, seed=opts.seed, progress=progress)
        return nonrigid_response(result, model, rid)
    result = pipe.register(clouds[0], clouds[1], num_steps=opts.num_steps, seed=opts.seed,
                           voxel_size=opts.voxel_size, refine=opts.refine, num_hypotheses=k_hyp,
                           progress=progress, escalate_to=escalate)
    return register_response(result, model, rid, opts.return_steps)


def cmd_register(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    s = Settings()
    bar = tqdm(total=1, desc="register", unit="step", disable=args.quiet, file=sys.stderr, dynamic_ncols=True)

    def progress(stage: str, done: int, total: int) -> None:
        if stage == "denoise" and total:
            bar.total = total
            bar.n = done
        bar.set_postfix_str(stage)
        bar.refresh()

    rid = f"cli-{uuid.uuid4().hex[:12]}"
    try:
        doc = (_image_to_cloud if args.mode == "image_to_cloud" else _clouds)(args, s, progress, rid)
    finally:
        bar.close()
    text = json.dumps(doc, indent=1)
    if args.out:
        Path(args.out).write_text(text + "\n")
        t = doc["transformation"]
        quality = {"rigid": lambda: f"fitness {doc['fitness']:.3f}, ambiguity {doc['ambiguity']:.2f}",
                   "nonrigid": lambda: f"{doc['num_correspondences']} correspondences, flow supported "
                                       f"{doc['flow_supported_ratio']:.2f}",
                   "image_to_cloud": lambda: f"route {doc['route']}, {doc['num_inliers']} inliers, registered "
                                             f"{doc['registered']}"}[args.mode]()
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
    r.add_argument("--intrinsics", help="mode image_to_cloud: JSON {fx, fy, cx, cy} of the image, pixels")
    r.add_argument("--depth", help="mode image_to_cloud: 16-bit depth PNG registered to the image")
    r.add_argument("--depth-scale", type=float, help="mode image_to_cloud: depth value / scale = metres (1000)")
    r.add_argument("--rgb-route", default="auto", help="mode image_to_cloud without --depth: auto, depth, matching")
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
