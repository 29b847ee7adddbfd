"""Export the monocular depth net (variant "mono_depth") to ``depth.onnx`` + ``manifest.json``.

    python export/export_depth.py --checkpoint models/checkpoints/diffreg-depth-0.1.0.pt \
        --out artifacts/diffreg-depth-0.1.0
    python export/export_depth.py --tiny-random --out /tmp/tiny-depth      # random-init small net (tests)

Same steps and manifest format as ``export/export_onnx.py``: named I/O with dynamic ``height`` / ``width``,
``diffreg.*`` metadata, ``onnx.checker``, torch-vs-ORT parity at three image sizes none of which is the traced
one, then the manifest, all in a staging folder that replaces ``--out`` only when every step passed. The
manifest has no DDIM schedule (the net is one forward pass) and one graph, ``depth``.

Graph contract (float32):
    depth  image (1, 3, height, width) RGB in [0, 1], rays (1, 2, height, width) = ((u - cx) / fx, (v - cy) / fy)
           at integer pixel centres; height and width multiples of 8 -> depth (1, 1, height, width) metres
"""
from __future__ import annotations

import argparse
import datetime as _dt
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:                                              # `python export/export_depth.py`
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from torch import nn  # noqa: E402

from export.export_onnx import (FORMAT_VERSION, OPSET, _add_metadata, _export, _io_spec, git_commit,  # noqa: E402
                                parity_check, publish, sha256)
from models.config import MonoDepthConfig, tiny_depth_config  # noqa: E402
from models.depth import MonoDepthNet, ray_grid  # noqa: E402

INPUTS = ("image", "rays")
OUTPUTS = ("depth",)
EXPORT_SIZE = (72, 56)                                   # (width, height) traced at; differs from every parity size
PARITY_SIZES = ((160, 120), (320, 240), (96, 64))
DYNAMIC = {"image": {2: "height", 3: "width"}, "rays": {2: "height", 3: "width"}, "depth": {2: "height", 3: "width"}}


class DepthGraph(nn.Module):
    """image (1, 3, H, W), rays (1, 2, H, W) -> (depth (1, 1, H, W),)."""

    def __init__(self, model: MonoDepthNet) -> None:
        super().__init__()
        self.model = model

    def forward(self, image: torch.Tensor, rays: torch.Tensor) -> tuple[torch.Tensor]:
        return (self.model(image, rays),)


def example_inputs(width: int, height: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    f = 585.0 * width / 640.0
    return torch.rand(1, 3, height, width, generator=g), ray_grid(width, height, f, f, width / 2.0, height / 2.0)


def parity(module: nn.Module, path: Path) -> float:
    """Max abs torch-vs-ORT difference over PARITY_SIZES; raises outside export_onnx's tolerance."""
    return parity_check(module, path, ((f"{w}x{h}", example_inputs(w, h, seed=w)) for w, h in PARITY_SIZES), INPUTS)


def build_manifest(cfg: MonoDepthConfig, source: str, entries: dict[str, Any]) -> dict[str, Any]:
    return {"format_version": FORMAT_VERSION, "model_name": cfg.model_name, "version": cfg.version,
            "variant": cfg.variant, "git_commit": git_commit(),
            "exported_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "source_checkpoint": source, "config": cfg.to_dict(), "graphs": entries}


def export(model: MonoDepthNet, cfg: MonoDepthConfig, out: Path, source: str) -> dict[str, Any]:
    """Export the graph and the manifest into ``out`` (atomically replaced): -> manifest dict."""
    model.eval()
    out = out.resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".staging-", dir=out.parent))
    try:
        graph = DepthGraph(model).eval()       # eval(): BatchNorm with running statistics
        path = stage / "depth.onnx"
        _export(graph, example_inputs(*EXPORT_SIZE), path, INPUTS, OUTPUTS, DYNAMIC)
        _add_metadata(path, cfg, "depth")      # type: ignore[arg-type]  # duck-typed: to_dict, model_name, version
        diff = parity(graph, path)
        print(f"depth.onnx: parity max abs diff {diff:.2e} over (W, H) in {PARITY_SIZES}")
        entry = {"file": path.name, "sha256": sha256(path), "opset": OPSET, **_io_spec(path),
                 "parity_max_abs_diff": diff}
        got = [i["name"] for i in entry["inputs"]]
        if got != list(INPUTS):
            raise RuntimeError(f"depth: exported inputs {got} != {list(INPUTS)}")
        return publish(stage, out, build_manifest(cfg, source, {"depth": entry}))
    finally:
        if stage.exists():
            shutil.rmtree(stage)


def load_model(checkpoint: Path) -> tuple[MonoDepthNet, MonoDepthConfig]:
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    cfg = MonoDepthConfig.from_dict(ck["config"])
    model = MonoDepthNet(cfg)
    model.load_state_dict(ck["model"])
    return model.eval(), cfg


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, help="torch checkpoint written by models.train_depth")
    ap.add_argument("--tiny-random", action="store_true", help="random-init tiny config, seed 0")
    ap.add_argument("--out", type=Path, default=ROOT / "artifacts" / "diffreg-depth-0.1.0")
    args = ap.parse_args(argv)
    if args.tiny_random:
        torch.manual_seed(0)
        cfg = tiny_depth_config()
        model = MonoDepthNet(cfg).eval()
        nn.init.normal_(model.head.weight, std=0.3)  # the trained-from-zero head would make the output constant
        source = "random-init(seed=0)"
    elif args.checkpoint:
        model, cfg = load_model(args.checkpoint)
        source = args.checkpoint.name
    else:
        ap.error("give --checkpoint or --tiny-random")
    m = export(model, cfg, args.out, source)
    print(f"wrote {args.out}: {', '.join(g['file'] for g in m['graphs'].values())}, manifest.json")


if __name__ == "__main__":
    main()
