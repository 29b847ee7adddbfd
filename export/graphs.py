"""Graph wrappers: modules whose ``forward`` signature *is* the ONNX contract.

The same I/O names appear here, in ``manifest.json`` and at the service call sites
(``service/pipeline/__init__.py``). Dynamic axes use the shared symbols ``num_src`` / ``num_ref``.
"""
from __future__ import annotations

import torch
from torch import nn

from models.model import DiffReg

BACKBONE_INPUTS = ("src_patch_feats", "src_point_feats", "src_points_c", "src_normals_c",
                   "ref_patch_feats", "ref_point_feats", "ref_points_c", "ref_normals_c")
BACKBONE_OUTPUTS = ("src_feats", "ref_feats")
DENOISER_INPUTS = ("x_t", "t", "src_feats", "ref_feats", "src_points_c", "ref_points_c")
DENOISER_OUTPUTS = ("x0_pred", "warp_src_to_ref")


class BackboneGraph(nn.Module):
    """src_patch_feats (num_src, k, 7), src_point_feats (num_src, 4), src_points_c (num_src, 3),
    src_normals_c (num_src, 3), same for ref -> src_feats (num_src, d), ref_feats (num_ref, d). All float32."""

    def __init__(self, model: DiffReg) -> None:
        super().__init__()
        self.backbone = model.backbone

    def forward(self, src_patch_feats: torch.Tensor, src_point_feats: torch.Tensor, src_points_c: torch.Tensor,
                src_normals_c: torch.Tensor, ref_patch_feats: torch.Tensor, ref_point_feats: torch.Tensor,
                ref_points_c: torch.Tensor, ref_normals_c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.backbone(src_patch_feats, src_point_feats, src_points_c, src_normals_c,
                             ref_patch_feats, ref_point_feats, ref_points_c, ref_normals_c)


class DenoiserGraph(nn.Module):
    """One g_theta evaluation. x_t (num_src, num_ref), t (1,) training-timestep value, feats, superpoints
    -> x0_pred (num_src, num_ref) in [0, 1], warp_src_to_ref (4, 4) (the pose read off x_t). All float32."""

    def __init__(self, model: DiffReg) -> None:
        super().__init__()
        self.denoiser = model.denoiser

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, src_feats: torch.Tensor, ref_feats: torch.Tensor,
                src_points_c: torch.Tensor, ref_points_c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.denoiser(x_t, t, src_feats, ref_feats, src_points_c, ref_points_c)


def example_inputs(model: DiffReg, num_src: int, num_ref: int, patch_k: int, seed: int = 0
                   ) -> tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]:
    """Random inputs of the right shapes: -> (backbone inputs, denoiser inputs)."""
    g = torch.Generator().manual_seed(seed)
    b = model.backbone
    pd = b.encoder.local[0].in_features
    sd = b.encoder.head[0].in_features - 4 * b.encoder.local[0].out_features
    d = b.encoder.head[-1].out_features
    def unit(n: int) -> torch.Tensor:
        v = torch.randn(n, 3, generator=g)
        return v / v.norm(dim=1, keepdim=True)

    bb = (torch.rand(num_src, patch_k, pd, generator=g), torch.rand(num_src, sd, generator=g),
          torch.randn(num_src, 3, generator=g), unit(num_src), torch.rand(num_ref, patch_k, pd, generator=g),
          torch.rand(num_ref, sd, generator=g), torch.randn(num_ref, 3, generator=g), unit(num_ref))
    dn = (torch.randn(num_src, num_ref, generator=g), torch.tensor([500.0]),
          torch.randn(num_src, d, generator=g), torch.randn(num_ref, d, generator=g), bb[2], bb[6])
    return bb, dn
