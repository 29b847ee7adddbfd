"""Export a checkpoint to ``backbone.onnx`` + ``denoiser.onnx`` + ``manifest.json``.

    python export/export_onnx.py --checkpoint models/checkpoints/diffreg-pc2pc-0.2.0.pt \
        --out artifacts/diffreg-pc2pc-0.2.0
    python export/export_onnx.py --tiny-random --out tests/golden/tiny   # golden test artifacts
    python export/export_onnx.py --tiny-random --variant nonrigid --out tests/golden/tiny-nonrigid

Steps, all in a staging folder that replaces ``--out`` only when every one passed: export with named I/O and
dynamic ``num_src`` / ``num_ref`` axes, write ``diffreg.*`` metadata, ``onnx.checker``, torch-vs-ORT parity
at several (N, M) with N != M, then the manifest (config, schedule arrays, graph hashes, I/O contract).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, Iterable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:                                              # `python export/export_onnx.py`
    sys.path.insert(0, str(ROOT))

import onnx  # noqa: E402
import onnxruntime as ort  # noqa: E402
import torch  # noqa: E402

from export.graphs import (BACKBONE_INPUTS, BACKBONE_OUTPUTS, DENOISER_INPUTS, DENOISER_OUTPUTS,  # noqa: E402
                           BackboneGraph, DenoiserGraph, example_inputs)
from models.config import DiffRegConfig, tiny_config, tiny_nonrigid_config  # noqa: E402
from models.model import DiffReg  # noqa: E402
from models.schedule import alpha_bar_schedule, inference_timesteps  # noqa: E402

FORMAT_VERSION = 1
OPSET = 17
PARITY_SIZES = ((37, 53), (128, 96), (300, 257))
PARITY_RTOL, PARITY_ATOL = 1e-4, 1e-5

DYNAMIC = {
    "backbone": {"src_patch_feats": {0: "num_src"}, "src_point_feats": {0: "num_src"}, "src_points_c": {0: "num_src"},
                 "src_normals_c": {0: "num_src"}, "ref_patch_feats": {0: "num_ref"}, "ref_point_feats": {0: "num_ref"},
                 "ref_points_c": {0: "num_ref"}, "ref_normals_c": {0: "num_ref"},
                 "src_feats": {0: "num_src"}, "ref_feats": {0: "num_ref"}},
    "denoiser": {"x_t": {0: "num_src", 1: "num_ref"}, "src_feats": {0: "num_src"}, "ref_feats": {0: "num_ref"},
                 "src_points_c": {0: "num_src"}, "ref_points_c": {0: "num_ref"},
                 "x0_pred": {0: "num_src", 1: "num_ref"}},
}


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except Exception:
        return "unknown"


def _export(module: torch.nn.Module, args: tuple[torch.Tensor, ...], path: Path, inputs: tuple[str, ...],
            outputs: tuple[str, ...], dynamic: dict[str, dict[int, str]]) -> None:
    # Legacy (TorchScript) exporter: with dynamic_axes it keeps num_src / num_ref symbolic; shape-derived
    # values inside the model are computed with tensor ops (see models/sinkhorn.py) so nothing is baked in.
    torch.onnx.export(module, args, str(path), input_names=list(inputs), output_names=list(outputs),
                      dynamic_axes=dynamic, opset_version=OPSET, dynamo=False, do_constant_folding=True)


def _add_metadata(path: Path, cfg: DiffRegConfig, graph: str) -> None:
    m = onnx.load(str(path))
    meta = {"diffreg.config": json.dumps(cfg.to_dict(), sort_keys=True), "diffreg.model_name": cfg.model_name,
            "diffreg.version": cfg.version, "diffreg.graph": graph}
    del m.metadata_props[:]
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    onnx.checker.check_model(m, full_check=True)
    onnx.save(m, str(path))


def _io_spec(path: Path) -> dict[str, list[dict[str, Any]]]:
    m = onnx.load(str(path))

    def one(v: Any) -> dict[str, Any]:
        tt = v.type.tensor_type
        dims = [d.dim_param if d.dim_param else int(d.dim_value) for d in tt.shape.dim]
        return {"name": v.name, "dtype": onnx.helper.tensor_dtype_to_np_dtype(tt.elem_type).name, "shape": dims}

    return {"inputs": [one(v) for v in m.graph.input], "outputs": [one(v) for v in m.graph.output]}


def parity_check(module: torch.nn.Module, path: Path, cases: Iterable[tuple[str, tuple[torch.Tensor, ...]]],
                 names: tuple[str, ...]) -> float:
    """Max abs torch-vs-ORT difference of the graph at ``path`` over ``cases`` ((label, inputs) pairs; the
    module returns a tuple of outputs); raises on a shape mismatch or outside the tolerance, naming the case."""
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    module.eval()
    worst = 0.0
    for label, args in cases:
        with torch.no_grad():
            ref = module(*args)
        got = sess.run(None, {k: a.numpy() for k, a in zip(names, args)})
        for r, g in zip(ref, got):
            if tuple(r.shape) != g.shape:
                raise RuntimeError(f"{path.name}: shape {g.shape} != torch {tuple(r.shape)} at {label}")
            diff = float(np.abs(r.numpy() - g).max())
            worst = max(worst, diff)
            if not np.allclose(g, r.numpy(), rtol=PARITY_RTOL, atol=PARITY_ATOL * max(1.0, float(r.abs().max()))):
                raise RuntimeError(f"{path.name}: torch vs ORT mismatch at {label}: max abs diff {diff:.3g}")
    return worst


def parity(module: torch.nn.Module, path: Path, make_args: Any, names: tuple[str, ...]) -> float:
    """``parity_check`` over PARITY_SIZES: ``make_args(n, m)`` gives the inputs at (N, M)."""
    return parity_check(module, path, ((f"(N, M) = ({n}, {m})", make_args(n, m)) for n, m in PARITY_SIZES), names)


def build_manifest(cfg: Any, source: str, entries: dict[str, Any]) -> dict[str, Any]:
    """The manifest of any variant's export: config, DDIM schedule arrays, graph entries (hash, I/O, parity)."""
    d = cfg.diffusion
    return {
        "format_version": FORMAT_VERSION,
        "model_name": cfg.model_name,
        "version": cfg.version,
        "variant": cfg.variant,
        "git_commit": git_commit(),
        "exported_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "source_checkpoint": source,
        "config": cfg.to_dict(),
        "schedule": {
            "num_train_timesteps": d.num_train_timesteps,
            "timestep_spacing": "linspace_int_descending",
            "alpha_bar": alpha_bar_schedule(d.num_train_timesteps, d.beta_schedule, d.cosine_s).tolist(),
            "timesteps": inference_timesteps(d.num_inference_steps, d.num_train_timesteps).tolist(),
        },
        "graphs": entries,
    }


def publish(stage: Path, out: Path, manifest: dict[str, Any]) -> dict[str, Any]:
    """Write the manifest into the staging folder, then let it replace ``out``: -> manifest."""
    (stage / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    if out.exists():
        shutil.rmtree(out)
    stage.replace(out)
    return manifest


def export(model: DiffReg, cfg: DiffRegConfig, out: Path, source: str) -> dict[str, Any]:
    """Export both graphs and the manifest into ``out`` (atomically replaced): -> manifest dict."""
    model.eval()
    k = cfg.preprocess.patch_k
    out = out.resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".staging-", dir=out.parent))
    try:
        # eval(): torch.onnx.export restores the wrapper's mode afterwards, which would flip BatchNorm back
        graphs = {"backbone": (BackboneGraph(model).eval(), BACKBONE_INPUTS, BACKBONE_OUTPUTS, 0),
                  "denoiser": (DenoiserGraph(model).eval(), DENOISER_INPUTS, DENOISER_OUTPUTS, 1)}
        entries: dict[str, Any] = {}
        for name, (mod, ins, outs, which) in graphs.items():
            path = stage / f"{name}.onnx"
            _export(mod, example_inputs(model, 61, 47, k)[which], path, ins, outs, DYNAMIC[name])
            _add_metadata(path, cfg, name)
            io = _io_spec(path)
            if [i["name"] for i in io["inputs"]] != list(ins):
                raise RuntimeError(f"{name}: exported inputs {[i['name'] for i in io['inputs']]} != {list(ins)}")
            diff = parity(mod, path, lambda n, m, w=which: example_inputs(model, n, m, k, seed=n)[w], ins)
            print(f"{name}.onnx: parity max abs diff {diff:.2e} over (N, M) in {PARITY_SIZES}")
            entries[name] = {"file": path.name, "sha256": sha256(path), "opset": OPSET, **io,
                             "parity_max_abs_diff": diff}
        return publish(stage, out, build_manifest(cfg, source, entries))
    finally:
        if stage.exists():
            shutil.rmtree(stage)


def apply_overrides(cfg: Any, items: list[str]) -> Any:
    """``pose.key=value``, ``flow.key=value``, ``diffusion.num_inference_steps=S`` and ``version=X.Y.Z``
    overrides: values the service reads, never baked into the graphs (the default DDIM schedule is written to the
    manifest from S; a new version names an export whose service-side parameters differ from an earlier export of
    the same checkpoint). Works for every variant's config class (it is rebuilt with ``type(cfg).from_dict``)."""
    d = cfg.to_dict()
    for item in items:
        key, _, value = item.partition("=")
        if key == "version" and value:
            d["version"] = value
            continue
        section, _, name = key.partition(".")
        ok = (section in ("pose", "flow") and name in d.get(section, {})) or \
            (section, name) == ("diffusion", "num_inference_steps")
        if not ok:
            raise SystemExit(f"--set {item!r}: only version, diffusion.num_inference_steps, pose.<key> with key in "
                             f"{sorted(d['pose'])} or flow.<key> with key in {sorted(d.get('flow', {}))}")
        old = d[section][name]
        if isinstance(old, bool):                  # bool("false") is True: spell booleans out
            if value.lower() not in ("true", "false", "1", "0"):
                raise SystemExit(f"--set {item!r}: {key} is true or false")
            d[section][name] = value.lower() in ("true", "1")
        else:
            d[section][name] = type(old)(value)
    return type(cfg).from_dict(d)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, help="torch checkpoint written by models.train")
    ap.add_argument("--tiny-random", action="store_true", help="random-init tiny config, seed 0 (golden tests)")
    ap.add_argument("--variant", choices=("pc2pc", "nonrigid"), default="pc2pc",
                    help="with --tiny-random: the tiny config of this variant")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a service-side parameter (no effect on the graphs), e.g. pose.ransac_iterations=50000 "
                         "or diffusion.num_inference_steps=1 (the default DDIM steps)")
    args = ap.parse_args(argv)

    def tiny() -> DiffRegConfig:
        return tiny_nonrigid_config() if args.variant == "nonrigid" else tiny_config()

    from models.train import load_model
    run_cli(ap, args, tiny, DiffReg, load_model, export)


def run_cli(ap: argparse.ArgumentParser, args: argparse.Namespace, tiny: Any, model_cls: Any, load: Any,
            export_fn: Any) -> None:
    """The rest of every variant's export CLI: random-init tiny model or checkpoint, overrides, export."""
    if args.tiny_random:
        torch.manual_seed(0)
        cfg = tiny()
        model, source = model_cls(cfg), "random-init(seed=0)"
    elif args.checkpoint:
        model, cfg = load(args.checkpoint)
        source = args.checkpoint.name
    else:
        ap.error("give --checkpoint or --tiny-random")
    cfg = apply_overrides(cfg, args.set)
    m = export_fn(model, cfg, args.out, source)
    print(f"wrote {args.out}: {', '.join(g['file'] for g in m['graphs'].values())}, manifest.json")

if __name__ == "__main__":
    main()
