"""Monocular metric depth from one RGB image (the RGB-only image-to-cloud route of issue #5).

Why this exists: the learned 2-D / 3-D matcher (``models/i2c.py``) trained here from scratch does not
register (0 % recall, inlier ratio ~2 %: its image branch must learn geometry from appearance through a
matching loss only). A dense depth target is a far stronger signal. The RGB-only route therefore *lifts* the
image: this net predicts depth, the service back-projects it and registers that cloud with the rigid Diff-Reg
model (as for RGB-D), then fits a similarity (scale-aware ICP) since a monocular scale is only approximate.

    image (B, 3, H, W) in [0, 1], rays (B, 2, H, W)  ->  normalise, concat (5 channels)
      enc1 stride 2 (C0) -> enc2 stride 4 (C1) -> enc3 stride 8 (C2)
      context at 1/8: residual dilated 3x3 blocks + a global-average-pool branch (room-scale layout)
      dec: up x2 + skip enc2 -> up x2 + skip enc1 -> 1x1 head -> log-depth at 1/2 -> up x2 -> exp
    -> depth (B, 1, H, W) metres

Plain conv / BatchNorm / ReLU / bilinear ``scale_factor`` resizes only, so the graph runs at any H, W that
are multiples of 8 (nothing derived from a shape is baked: shared/notes/onnx-export-facts.md).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from models.config import MonoDepthConfig


def _conv(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class _Res(nn.Module):
    """Two 3x3 convs (the first dilated) with a residual connection."""

    def __init__(self, c: int, dilation: int = 1) -> None:
        super().__init__()
        self.a = _conv(c, c, dilation=dilation)
        self.b = nn.Sequential(nn.Conv2d(c, c, 3, padding=1, bias=False), nn.BatchNorm2d(c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.b(self.a(x)))


class MonoDepthNet(nn.Module):
    def __init__(self, cfg: MonoDepthConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c0, c1, c2 = cfg.channels
        self.register_buffer("mean", torch.tensor(cfg.mean, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(cfg.std, dtype=torch.float32).view(1, 3, 1, 1))
        self.enc1 = nn.Sequential(_conv(5, c0, 2), _Res(c0))
        self.enc2 = nn.Sequential(_conv(c0, c1, 2), _Res(c1))
        self.enc3 = nn.Sequential(_conv(c1, c2, 2), _Res(c2))
        self.context = nn.Sequential(*[_Res(c2, d) for d in cfg.dilations])
        self.pool = nn.Sequential(nn.Linear(c2, c2), nn.ReLU(inplace=True), nn.Linear(c2, c2))
        self.dec2 = nn.Sequential(_conv(c2 + c1, c1), _Res(c1))
        self.dec1 = nn.Sequential(_conv(c1 + c0, c0), _Res(c0))
        self.head = nn.Conv2d(c0, 1, 1)
        nn.init.zeros_(self.head.weight)
        nn.init.constant_(self.head.bias, math.log(cfg.init_depth))

    def log_depth_half(self, image: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
        """Log-depth at half resolution (B, 1, H / 2, W / 2): what training supervises."""
        x = torch.cat([(image - self.mean) / self.std, rays], dim=1)
        e1 = self.enc1(x)
        e2 = self.enc2(e1)
        e3 = self.context(self.enc3(e2))
        g = self.pool(e3.mean(dim=(2, 3)))[:, :, None, None]
        e3 = e3 + g
        d2 = self.dec2(torch.cat([F.interpolate(e3, scale_factor=2.0, mode="bilinear", align_corners=False), e2], 1))
        d1 = self.dec1(torch.cat([F.interpolate(d2, scale_factor=2.0, mode="bilinear", align_corners=False), e1], 1))
        return self.head(d1)

    def forward(self, image: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
        """image (B, 3, H, W) RGB in [0, 1], rays (B, 2, H, W) -> depth (B, 1, H, W) metres."""
        half = self.log_depth_half(image, rays)
        return torch.exp(F.interpolate(half, scale_factor=2.0, mode="bilinear", align_corners=False))


def ray_grid(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> torch.Tensor:
    """(1, 2, H, W) float32 ((u - cx) / fx, (v - cy) / fy) at integer pixel centres (the OpenCV convention of
    ``service.pipeline.image_to_cloud.backproject``)."""
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64),
                          indexing="ij")
    return torch.stack([(u - cx) / fx, (v - cy) / fy]).float()[None]
