"""Export an image-to-cloud (variant "i2c") checkpoint to ``backbone.onnx`` + ``denoiser.onnx`` + ``manifest.json``.

    python export/export_i2c.py --checkpoint models/checkpoints/diffreg-i2c-0.2.5.pt \
        --out artifacts/diffreg-i2c-0.2.5 --set pose.min_confidence=0.0 --set diffusion.num_inference_steps=1
    python export/export_i2c.py --tiny-random --out /tmp/tiny-i2c      # random-init tiny model

Same steps and manifest format as ``export/export_onnx.py`` (whose helpers this reuses): export with named
I/O and dynamic axes (``height``, ``width``, ``num_patches``, ``num_cloud``), ``diffreg.*`` metadata,
``onnx.checker``, torch-vs-ORT parity, then the manifest, all in a staging folder that replaces ``--out``
only when every step passed. Parity: the backbone at two image sizes and several cloud sizes, the denoiser
at several (P, M) with P != M.

Graph contract (all float32):
    backbone  image (1, 3, height, width) RGB in [0, 1], height and width multiples of 8;
              img_pixels (num_patches, 2) patch centres (u, v) in pixels, row-major, num_patches =
              (height / 8) (width / 8) (``models.data.i2c_dataset.patch_grid``);
              cloud_patch_feats (num_cloud, k, 7), cloud_point_feats (num_cloud, 4), cloud_points_c
              (num_cloud, 3), cloud_normals_c (num_cloud, 3) from ``service.pipeline.preprocess.prepare_cloud``,
              and for a model with ``fusion.cloud_color`` cloud_patch_colors (num_cloud, k, 3) RGB in [0, 1]
              (``CloudInputs.patch_colors``)
              -> img_feats (num_patches, d), cloud_feats (num_cloud, d)
    denoiser  x_t (num_patches, num_cloud), t (1,) training-timestep value, img_feats, cloud_feats,
              img_pixels, cloud_points_c -> x0_pred (num_patches, num_cloud) in [0, 1]
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:                                              # `python export/export_i2c.py`
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from torch import nn  # noqa: E402

from export.export_onnx import (OPSET, _add_metadata, _export, _io_spec,  # noqa: E402
                                build_manifest, parity, parity_check, publish, run_cli, sha256)
from models.config import I2CConfig, tiny_i2c_config  # noqa: E402
from models.data.i2c_dataset import patch_grid  # noqa: E402
from models.i2c import DiffRegI2C  # noqa: E402

BACKBONE_INPUTS = ("image", "img_pixels", "cloud_patch_feats", "cloud_point_feats", "cloud_points_c",
                   "cloud_normals_c")
COLOR_INPUT = "cloud_patch_colors"                # (num_cloud, k, 3) RGB in [0, 1]: fusion.cloud_color models only
BACKBONE_OUTPUTS = ("img_feats", "cloud_feats")
DENOISER_INPUTS = ("x_t", "t", "img_feats", "cloud_feats", "img_pixels", "cloud_points_c")
DENOISER_OUTPUTS = ("x0_pred",)
EXPORT_IMAGE = (72, 56)                           # (width, height) traced at; differs from every parity size
EXPORT_CLOUD = 61
BACKBONE_PARITY = (((160, 120), 257), ((160, 120), 512), ((96, 64), 37))   # ((W, H), M)

DYNAMIC = {
    "backbone": {"image": {2: "height", 3: "width"}, "img_pixels": {0: "num_patches"},
                 "cloud_patch_feats": {0: "num_cloud"}, "cloud_point_feats": {0: "num_cloud"},
                 "cloud_points_c": {0: "num_cloud"}, "cloud_normals_c": {0: "num_cloud"},
                 COLOR_INPUT: {0: "num_cloud"},
                 "img_feats": {0: "num_patches"}, "cloud_feats": {0: "num_cloud"}},
    "denoiser": {"x_t": {0: "num_patches", 1: "num_cloud"}, "img_feats": {0: "num_patches"},
                 "cloud_feats": {0: "num_cloud"}, "img_pixels": {0: "num_patches"},
                 "cloud_points_c": {0: "num_cloud"}, "x0_pred": {0: "num_patches", 1: "num_cloud"}},
}


class I2CBackboneGraph(nn.Module):
    """image (1, 3, H, W), img_pixels (P, 2), cloud_patch_feats (M, k, 7), cloud_point_feats (M, 4),
    cloud_points_c (M, 3), cloud_normals_c (M, 3) -> img_feats (P, d), cloud_feats (M, d)."""

    def __init__(self, model: DiffRegI2C) -> None:
        super().__init__()
        self.backbone = model.backbone

    def forward(self, image: torch.Tensor, img_pixels: torch.Tensor, cloud_patch_feats: torch.Tensor,
                cloud_point_feats: torch.Tensor, cloud_points_c: torch.Tensor, cloud_normals_c: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.backbone(image, img_pixels, cloud_patch_feats, cloud_point_feats, cloud_points_c, cloud_normals_c)


class I2CColorBackboneGraph(I2CBackboneGraph):
    """``I2CBackboneGraph`` plus cloud_patch_colors (M, k, 3), for a model with ``fusion.cloud_color``."""

    def forward(self, image: torch.Tensor, img_pixels: torch.Tensor, cloud_patch_feats: torch.Tensor,  # type: ignore[override]
                cloud_point_feats: torch.Tensor, cloud_points_c: torch.Tensor, cloud_normals_c: torch.Tensor,
                cloud_patch_colors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.backbone(image, img_pixels, cloud_patch_feats, cloud_point_feats, cloud_points_c, cloud_normals_c,
                             cloud_patch_colors)


def backbone_input_names(cfg: I2CConfig) -> tuple[str, ...]:
    """The backbone graph's inputs: BACKBONE_INPUTS, plus COLOR_INPUT for a colour model."""
    return BACKBONE_INPUTS + ((COLOR_INPUT,) if cfg.fusion.cloud_color else ())


class I2CDenoiserGraph(nn.Module):
    """One g_theta evaluation: x_t (P, M), t (1,), img_feats (P, d), cloud_feats (M, d), img_pixels (P, 2),
    cloud_points_c (M, 3) -> x0_pred (P, M)."""

    def __init__(self, model: DiffRegI2C) -> None:
        super().__init__()
        self.denoiser = model.denoiser

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, img_feats: torch.Tensor, cloud_feats: torch.Tensor,
                img_pixels: torch.Tensor, cloud_points_c: torch.Tensor) -> tuple[torch.Tensor]:
        # a 1-tuple, as every graph wrapper: export_onnx.parity zips the outputs (a bare tensor would be
        # iterated row by row)
        return (self.denoiser(x_t, t, img_feats, cloud_feats, img_pixels, cloud_points_c),)


def _unit(n: int, g: torch.Generator) -> torch.Tensor:
    v = torch.randn(n, 3, generator=g)
    return v / v.norm(dim=1, keepdim=True)


def backbone_inputs(cfg: I2CConfig, width: int, height: int, num_cloud: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Random backbone inputs of the right shapes (cloud a few metres across, like the training clouds)."""
    g = torch.Generator().manual_seed(seed)
    k, p = cfg.preprocess.patch_k, cfg.point
    base = (torch.rand(1, 3, height, width, generator=g), torch.from_numpy(patch_grid(width, height, cfg.image.stride)),
            torch.rand(num_cloud, k, p.patch_feat_dim, generator=g), torch.rand(num_cloud, p.point_feat_dim, generator=g),
            torch.randn(num_cloud, 3, generator=g), _unit(num_cloud, g))
    return base + ((torch.rand(num_cloud, k, 3, generator=g),) if cfg.fusion.cloud_color else ())


def denoiser_inputs(cfg: I2CConfig, num_patches: int, num_cloud: int, seed: int = 0, t: float = 500.0
                    ) -> tuple[torch.Tensor, ...]:
    """Random denoiser inputs: x_t = a noisy one-to-one matrix, patch pixels on a 160-wide grid."""
    g = torch.Generator().manual_seed(seed)
    d = cfg.denoiser.feat_dim
    x0 = torch.zeros(num_patches, num_cloud)
    n = min(num_patches, num_cloud) // 2
    x0[torch.randperm(num_patches, generator=g)[:n], torch.randperm(num_cloud, generator=g)[:n]] = 1.0
    x_t = 0.7 * x0 + 0.7 * torch.randn(num_patches, num_cloud, generator=g)
    pix = torch.rand(num_patches, 2, generator=g) * torch.tensor([160.0, 120.0])
    return (x_t, torch.tensor([t]), torch.randn(num_patches, d, generator=g), torch.randn(num_cloud, d, generator=g),
            pix, torch.randn(num_cloud, 3, generator=g))


def backbone_parity(module: nn.Module, path: Path, cfg: I2CConfig) -> float:
    """Max abs torch-vs-ORT difference of the backbone over BACKBONE_PARITY (two image sizes, P != M); raises
    outside the export_onnx tolerance."""
    return parity_check(module, path, ((f"{w}x{h}, M = {m}", backbone_inputs(cfg, w, h, m, seed=m))
                                       for (w, h), m in BACKBONE_PARITY), backbone_input_names(cfg))


def export(model: DiffRegI2C, cfg: I2CConfig, out: Path, source: str) -> dict[str, Any]:
    """Export both graphs and the manifest into ``out`` (atomically replaced): -> manifest dict."""
    model.eval()
    out = out.resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".staging-", dir=out.parent))
    try:
        entries: dict[str, Any] = {}
        # eval(): torch.onnx.export restores the wrapper's mode afterwards, which would flip BatchNorm back
        bb = (I2CColorBackboneGraph if cfg.fusion.cloud_color else I2CBackboneGraph)(model).eval()
        path = stage / "backbone.onnx"
        names = backbone_input_names(cfg)
        _export(bb, backbone_inputs(cfg, *EXPORT_IMAGE, EXPORT_CLOUD), path, names, BACKBONE_OUTPUTS,
                {k: v for k, v in DYNAMIC["backbone"].items() if k in names or k in BACKBONE_OUTPUTS})
        _add_metadata(path, cfg, "backbone")   # type: ignore[arg-type]  # duck-typed: to_dict, model_name, version
        diff_b = backbone_parity(bb, path, cfg)
        print(f"backbone.onnx: parity max abs diff {diff_b:.2e} over ((W, H), M) in {BACKBONE_PARITY}")
        entries["backbone"] = {"file": path.name, "sha256": sha256(path), "opset": OPSET, **_io_spec(path),
                               "parity_max_abs_diff": diff_b}

        dn = I2CDenoiserGraph(model).eval()
        path = stage / "denoiser.onnx"
        p0 = (EXPORT_IMAGE[0] // cfg.image.stride) * (EXPORT_IMAGE[1] // cfg.image.stride)
        _export(dn, denoiser_inputs(cfg, p0, EXPORT_CLOUD), path, DENOISER_INPUTS, DENOISER_OUTPUTS,
                DYNAMIC["denoiser"])
        _add_metadata(path, cfg, "denoiser")   # type: ignore[arg-type]
        # t varies with the size so both ends of the schedule (posterior scale cap, uniform read-off) are hit
        diff_d = parity(dn, path, lambda n, m: denoiser_inputs(cfg, n, m, seed=n, t=float((n * 37) % 1000)),
                        DENOISER_INPUTS)
        print(f"denoiser.onnx: parity max abs diff {diff_d:.2e} over (P, M) in export_onnx.PARITY_SIZES")
        entries["denoiser"] = {"file": path.name, "sha256": sha256(path), "opset": OPSET, **_io_spec(path),
                               "parity_max_abs_diff": diff_d}
        for name, ins in (("backbone", names), ("denoiser", DENOISER_INPUTS)):
            got = [i["name"] for i in entries[name]["inputs"]]
            if got != list(ins):
                raise RuntimeError(f"{name}: exported inputs {got} != {list(ins)}")
        return publish(stage, out, build_manifest(cfg, source, entries))
    finally:
        if stage.exists():
            shutil.rmtree(stage)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, help="torch checkpoint written by models.train_i2c")
    ap.add_argument("--tiny-random", action="store_true", help="random-init tiny config, seed 0")
    ap.add_argument("--out", type=Path, default=ROOT / "artifacts" / "diffreg-i2c-0.2.5")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a service-side parameter, e.g. diffusion.num_inference_steps=1")
    args = ap.parse_args(argv)
    from models.train_i2c import load_model
    run_cli(ap, args, tiny_i2c_config, DiffRegI2C, load_model, export)

if __name__ == "__main__":
    main()
