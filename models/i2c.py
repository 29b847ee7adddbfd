"""Image-to-cloud (2D-3D) Diff-Reg, issue #5: a backbone (once per pair) and g_theta over the P x M matching
matrix between P image patches and M cloud superpoints (looped by DDIM), plus a single-pass training head.

    image (1, 3, H, W) --CNN + FPN, stride 8--> patch feats (P, d)        P = (H / 8) (W / 8)
    cloud superpoints (prepare_cloud) --rigid PatchEncoder--> (M, d)
    --cross-modal transformer: image self-attn (2-D RoPE on patch pixels), cloud geometric self-attn
      (rotation-invariant, warm-started from pc2pc), image <-> cloud cross-attn--> img_feats, cloud_feats

    g_theta(x_t, t):  x_t --posterior read-off: Sinkhorn(s(x_t, t))--> conf_t (P, M)
        y_i = sum_j conf_ij q_j / sum_j conf_ij     each patch's hypothesised 3-D match (cloud frame)
        u_j = sum_i conf_ij p_i / sum_i conf_ij     each superpoint's hypothesised pixel
        [feats + time + (mass, peak) of conf_t] --self / cross attention; patch -> cloud with 3-D RoPE at
        (y_i, q_j) and a learned -beta |y_i - q_j|^2 locality bias; cloud -> patch likewise in pixels-->
        logits <W f_i, W' f_j> / sqrt(d) - gamma_i |y_i - q_j|^2 / sigma^2  --Sinkhorn(alpha)-->  x0_pred

Why these choices (where they differ from the 3-D model or from the official 2D-3D code):

* The rigid warp needs a pose from x_t; with an image and no depth (the service gets RGB only) a pose needs
  PnP, which has no ONNX-friendly closed form. The per-patch expected match y_i is the 2-D/3-D analogue:
  x_t reaches g_theta through y_i (positions) and through the read-off's mass and peak (features), so
  more DDIM steps do change the output.
* Read-off scale. Treating x_t itself as Sinkhorn log-scores (the 3-D models) gives a uniform plan here:
  x_t's entries are O(1) while log M = 6.2, so y_i would be the cloud centroid at every t. With Gaussian
  noise and a one-hot row, the posterior of "row i matches column j" given x_t is proportional to
  exp((sqrt(a_t) x_ij - a_t / 2) / (1 - a_t)); we use exactly these scores (capped at ``readoff_max_scale``
  near t = 0) with the dustbin at log M (prior: half the patches matched). a_t = alpha_bar[t] comes from a
  buffer filled by ``models.schedule`` (the same numbers the manifest ships), so no schedule formula is
  duplicated in the graph.
* Cloud self-attention in the backbone uses the rigid backbone's rotation-invariant geometric embedding
  instead of 3-D RoPE: the cloud arrives in an arbitrary frame (training rotates it uniformly over SO(3)),
  so absolute offset directions carry no information, and the warm-started rigid layers already know it.
  3-D RoPE is used in g_theta, where the keys (q_j) and the queries (y_i) share the cloud frame and the
  attention only needs "near my hypothesis", which RoPE's relative code plus the isotropic distance bias
  give in any frame.
* Separate projections for the two modalities in g_theta's matching logits (the 3-D code shares one
  between two clouds; an image patch and a superpoint are different kinds of token).
* The locality terms (-beta |y_i - q_j|^2 in the cross-attention, -gamma_i |y_i - q_j|^2 in the logits)
  are our addition to the RoPE the design asked for: they are rotation invariant, and beta / gamma are
  predicted per patch, so a patch can ignore an unreliable hypothesis (high t, diffuse read-off).
* No DINOv2 / DepthAnything (no pretrained weights here, and they dominate CPU latency): the image branch
  is a small CNN trained from scratch, so the paper's depth-based weighted-SVD warp is not available.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from models.backbone import PatchEncoder
from models.config import I2CConfig
from models.denoiser import timestep_embedding
from models.geometry import apply_rope, rope_cos_sin
from models.layers import AttentionLayer, GeometricEmbedding
from models.model import SinglePassHead
from models.schedule import alpha_bar_schedule
from models.sinkhorn import sinkhorn_plan


# ----------------------------------------------------------------------------------------------------------
# Positional codes and attention with a locality bias
# ----------------------------------------------------------------------------------------------------------


def rope2d_cos_sin(pix: torch.Tensor, dim: int, unit: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotary codes for 2-D positions: pix (N, 2) -> cos, sin (N, dim), dim divisible by 4.

    Same convention as ``geometry.rope_cos_sin`` (interleaved pairs, the u block then the v block).
    """
    nf = dim // 4
    freq = torch.exp(torch.arange(nf, dtype=pix.dtype) * (-2.0 * math.log(10000.0) / (dim // 2)))  # (nf,)
    ang = (pix / unit)[:, :, None] * freq[None, None, :]                   # (N, 2, nf)
    ang = torch.stack([ang, ang], dim=-1).flatten(1)                       # (N, dim)
    return torch.cos(ang), torch.sin(ang)


def pairwise_sq_dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """|a_i - b_j|^2: (N, c), (M, c) -> (N, M), exact (no |a|^2 + |b|^2 - 2ab cancellation)."""
    return ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)


class LocalAttention(AttentionLayer):
    """``AttentionLayer`` plus a per-query, per-head locality bias: logits_hij -= beta_hi * d2_ij.

    beta = softplus(W x_i + b) >= 0 is predicted from the query, so a patch whose hypothesis is unreliable
    (diffuse read-off, high t) can switch the bias off. Same parameter names as AttentionLayer otherwise.
    """

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__(dim, num_heads)
        self.beta = nn.Linear(dim, num_heads)
        nn.init.zeros_(self.beta.weight)
        nn.init.constant_(self.beta.bias, -2.0)                            # softplus(-2) = 0.13: mild at init

    def forward(self, x: torch.Tensor, s: torch.Tensor, rope_x: tuple[torch.Tensor, torch.Tensor] | None = None,
                rope_s: tuple[torch.Tensor, torch.Tensor] | None = None,
                rel: torch.Tensor | None = None, d2: torch.Tensor | None = None) -> torch.Tensor:
        """x (N, d) attends to s (M, d); d2 (N, M) normalised squared distances -> (N, d)."""
        q, k, v = self.q(x), self.k(s), self.v(s)
        if rope_x is not None and rope_s is not None:
            q, k = apply_rope(q, *rope_x), apply_rope(k, *rope_s)
        q = q.unflatten(-1, (self.h, self.dh)).transpose(0, 1)             # (h, N, dh)
        k = k.unflatten(-1, (self.h, self.dh)).transpose(0, 1)             # (h, M, dh)
        v = v.unflatten(-1, (self.h, self.dh)).transpose(0, 1)             # (h, M, dh)
        logits = q @ k.transpose(1, 2) / math.sqrt(self.dh)                # (h, N, M)
        if d2 is not None:
            beta = F.softplus(self.beta(x)).transpose(0, 1)                # (h, N)
            logits = logits - beta[:, :, None] * d2[None, :, :]
        msg = (logits.softmax(dim=-1) @ v).transpose(0, 1).flatten(1)      # (N, d)
        msg = self.norm1(self.o(msg))
        msg = self.norm2(self.mlp(torch.cat([x, msg], dim=1)))
        return x + msg


# ----------------------------------------------------------------------------------------------------------
# Backbone graph: image CNN + point encoder + cross-modal transformer
# ----------------------------------------------------------------------------------------------------------


def _conv_bn(cin: int, cout: int, k: int = 3, stride: int = 1) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout)]


class ResBlock(nn.Module):
    """Basic ResNet block: (1, cin, h, w) -> (1, cout, ceil(h / s), ceil(w / s))."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.body = nn.Sequential(*_conv_bn(cin, cout, 3, stride), nn.ReLU(inplace=True), *_conv_bn(cout, cout))
        self.skip = nn.Identity() if stride == 1 and cin == cout else nn.Sequential(*_conv_bn(cin, cout, 1, stride))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.body(x) + self.skip(x))


class ImageBackbone(nn.Module):
    """RGB in [0, 1] (1, 3, H, W), H and W multiples of 8 -> patch features (P, d), P = (H/8)(W/8), row-major.

    ResNet-style stages at 1/2, 1/4, 1/8, 1/16 and a one-level FPN (the 1/16 map, upsampled to the 1/8 map's
    size, is added to it), as the 2D3D-MATR image backbone but small and trained from scratch. BatchNorm:
    in eval / export it is a fixed affine map, so a patch's feature never depends on the image statistics.
    """

    def __init__(self, channels: tuple[int, ...], dim: int, mean: tuple[float, ...], std: tuple[float, ...]) -> None:
        super().__init__()
        c1, c2, c3, c4 = channels
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).reshape(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).reshape(1, 3, 1, 1))
        self.stem = nn.Sequential(*_conv_bn(3, c1, 3, 2), nn.ReLU(inplace=True),
                                  *_conv_bn(c1, c1), nn.ReLU(inplace=True))           # 1/2
        self.layer2 = nn.Sequential(ResBlock(c1, c2, 2), ResBlock(c2, c2))            # 1/4
        self.layer3 = nn.Sequential(ResBlock(c2, c3, 2), ResBlock(c3, c3))            # 1/8
        self.layer4 = nn.Sequential(ResBlock(c3, c4, 2), ResBlock(c4, c4))            # 1/16
        self.lat3 = nn.Conv2d(c3, dim, 1)
        self.lat4 = nn.Conv2d(c4, dim, 1)
        self.out = nn.Sequential(*_conv_bn(dim, dim), nn.ReLU(inplace=True), nn.Conv2d(dim, dim, 1))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = (image - self.mean) / self.std
        x8 = self.layer3(self.layer2(self.stem(x)))                        # (1, c3, H/8, W/8)
        x16 = self.layer4(x8)                                              # (1, c4, ceil(H/16), ceil(W/16))
        # size taken from the tensor (a Shape op in ONNX), so H and W stay dynamic; H/8 may be odd
        up = F.interpolate(self.lat4(x16), size=x8.shape[-2:], mode="bilinear", align_corners=False)
        f = self.out(self.lat3(x8) + up)                                   # (1, d, H/8, W/8)
        return f.flatten(2)[0].transpose(0, 1)                             # (P, d), row-major patches


class I2CBackbone(nn.Module):
    """image (1, 3, H, W), img_pixels (P, 2), cloud patch (M, k, 7), point (M, 4), xyz (M, 3), normals (M, 3)
    -> img_feats (P, d), cloud_feats (M, d)."""

    def __init__(self, cfg: I2CConfig) -> None:
        super().__init__()
        p, im, fu = cfg.point, cfg.image, cfg.fusion
        d = p.feat_dim
        if im.stride != 8:
            raise ValueError("the image backbone has three stride-2 stages: image.stride must be 8")
        self.stride, self.rope_pixel, self.dim = float(im.stride), fu.rope_pixel, d
        self.image = ImageBackbone(tuple(im.channels), d, tuple(im.mean), tuple(im.std))
        self.encoder = PatchEncoder(p.patch_feat_dim, p.point_feat_dim, p.hidden_dim, d)   # rigid, warm-started
        # colour: neighbour [shape features, RGB, RGB - patch mean] -> d, added to the shape features; its last
        # layer starts at zero, so a warm start from a colour-blind checkpoint starts as that model
        self.color = PatchEncoder(p.patch_feat_dim + 6, 3, p.hidden_dim, d) if fu.cloud_color else None
        if self.color is not None:
            nn.init.zeros_(self.color.head[-1].weight)
            nn.init.zeros_(self.color.head[-1].bias)
        self.geo = GeometricEmbedding(p.rel_dim, p.rel_freqs, p.rel_sigma, p.rel_signed)  # rigid, warm-started
        self.blocks = tuple(fu.blocks)
        self.img_layers = nn.ModuleList([AttentionLayer(d, fu.num_heads) for _ in fu.blocks])
        self.cloud_layers = nn.ModuleList([AttentionLayer(d, fu.num_heads, p.rel_dim if b == "self" else 0)
                                           for b in fu.blocks])

    def forward(self, image: torch.Tensor, img_pixels: torch.Tensor, cloud_patch: torch.Tensor,
                cloud_point: torch.Tensor, cloud_xyz: torch.Tensor, cloud_normals: torch.Tensor,
                cloud_colors: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """cloud_colors (M, k, 3) RGB in [0, 1]: required with ``fusion.cloud_color``, ignored without."""
        fi = self.image(image)                                             # (P, d)
        fc = self.encoder(cloud_patch, cloud_point)                        # (M, d)
        if self.color is not None:
            if cloud_colors is None:
                raise ValueError("this model (fusion.cloud_color) needs cloud_colors")
            mean = cloud_colors.mean(dim=1)                                # (M, 3)
            fc = fc + self.color(torch.cat([cloud_patch, cloud_colors, cloud_colors - mean[:, None, :]], dim=2), mean)
        pe = rope2d_cos_sin(img_pixels / self.stride, self.dim, self.rope_pixel)
        # laid out (M, rel_dim, M) in memory: AttentionLayer transposes it back, which is then contiguous,
        # instead of copying an (M, M, rel_dim) tensor in every layer (23 ms each at M = 512)
        geo = self.geo(cloud_xyz, cloud_normals).transpose(1, 2).contiguous().transpose(1, 2)  # (M, M, rel_dim)
        for kind, li, lc in zip(self.blocks, self.img_layers, self.cloud_layers):
            if kind == "self":
                fi = li(fi, fi, pe, pe)
                fc = lc(fc, fc, rel=geo)
            else:                                                          # sequential: cloud sees updated image
                fi = li(fi, fc)
                fc = lc(fc, fi)
        return fi, fc


# ----------------------------------------------------------------------------------------------------------
# g_theta
# ----------------------------------------------------------------------------------------------------------


class I2CDenoiserStep(nn.Module):
    """One g_theta evaluation: x_t (P, M), t (1,), img_feats (P, d), cloud_feats (M, d), img_pixels (P, 2),
    cloud_xyz (M, 3) -> x0_pred (P, M) in [0, 1] (Sinkhorn plan without the dustbins)."""

    def __init__(self, cfg: I2CConfig) -> None:
        super().__init__()
        dn, m, df = cfg.denoiser, cfg.matching, cfg.diffusion
        d = dn.feat_dim
        self.dim, self.iters, self.time_dim = d, m.sinkhorn_iterations, dn.time_embed_dim
        self.stride, self.rope_voxel, self.rope_pixel = float(cfg.image.stride), dn.rope_voxel, dn.rope_pixel
        self.sigma, self.pixel_sigma, self.max_scale = dn.locality_sigma, dn.pixel_sigma, dn.readoff_max_scale
        ab = alpha_bar_schedule(df.num_train_timesteps, df.beta_schedule, df.cosine_s)
        self.register_buffer("alpha_bar", torch.from_numpy(ab.astype(np.float32)), persistent=False)
        self.bin_score = nn.Parameter(torch.tensor(float(m.init_bin_score)))
        self.time_mlp = nn.Sequential(nn.Linear(dn.time_embed_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.in_img, self.in_cloud = nn.Linear(d, d), nn.Linear(d, d)
        self.hyp_img = nn.Sequential(nn.Linear(2, d), nn.SiLU(), nn.Linear(d, d))     # (mass, peak) -> feature
        self.hyp_cloud = nn.Sequential(nn.Linear(2, d), nn.SiLU(), nn.Linear(d, d))
        self.blocks = tuple(dn.blocks)
        self.img_layers = nn.ModuleList([LocalAttention(d, dn.num_heads) for _ in dn.blocks])
        self.cloud_layers = nn.ModuleList([LocalAttention(d, dn.num_heads) for _ in dn.blocks])
        self.match_img = nn.Linear(d, d, bias=False)
        self.match_cloud = nn.Linear(d, d, bias=False)
        self.keep = nn.Linear(d, 1)                                        # gamma_i: trust in y_i in the logits
        nn.init.zeros_(self.keep.weight)
        nn.init.constant_(self.keep.bias, -2.0)

    def read_off(self, x_t: torch.Tensor, t: torch.Tensor, img_pixels: torch.Tensor, cloud_xyz: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Hypotheses from x_t (no gradient): -> y (P, 3), patch stats (P, 2), u (M, 2), cloud stats (M, 2)."""
        with torch.no_grad():
            idx = t.reshape(-1)[:1].round().long().clamp(0, self.alpha_bar.shape[0] - 1)
            a = self.alpha_bar.index_select(0, idx)                        # (1,)
            scale = (a.sqrt() / (1.0 - a)).clamp(max=self.max_scale)
            scores = scale * (x_t - 0.5 * a.sqrt())                        # (P, M) log-posterior up to a const
            ones_m = torch.ones_like(x_t[0, :])
            conf = sinkhorn_plan(scores, torch.log(ones_m.sum()), self.iters)   # dustbin: log M
            mass_i, mass_j = conf.sum(1), conf.sum(0)                      # (P,), (M,)
            y = conf @ cloud_xyz / (mass_i[:, None] + 1e-6)                # (P, 3)
            u = conf.transpose(0, 1) @ img_pixels / (mass_j[:, None] + 1e-6)   # (M, 2)
            st_i = torch.stack([mass_i, conf.max(dim=1).values], dim=1)    # (P, 2)
            st_j = torch.stack([mass_j, conf.max(dim=0).values], dim=1)    # (M, 2)
        return y, st_i, u, st_j

    def scores(self, x_t: torch.Tensor, t: torch.Tensor, img_feats: torch.Tensor, cloud_feats: torch.Tensor,
               img_pixels: torch.Tensor, cloud_xyz: torch.Tensor) -> torch.Tensor:
        """The matching logits before the final Sinkhorn: -> (P, M)."""
        y, st_i, u, st_j = self.read_off(x_t, t, img_pixels, cloud_xyz)
        temb = self.time_mlp(timestep_embedding(t, self.time_dim))         # (1, d)
        fi = self.in_img(img_feats) + self.hyp_img(st_i) + temb
        fc = self.in_cloud(cloud_feats) + self.hyp_cloud(st_j) + temb
        pix = img_pixels / self.stride                                     # patch units
        u_p = u / self.stride
        pe_pix = rope2d_cos_sin(pix, self.dim, self.rope_pixel)
        pe_u = rope2d_cos_sin(u_p, self.dim, self.rope_pixel)
        pe_q = rope_cos_sin(cloud_xyz, self.dim, self.rope_voxel)
        pe_y = rope_cos_sin(y, self.dim, self.rope_voxel)
        d2_iy = pairwise_sq_dist(y, cloud_xyz) / self.sigma ** 2           # (P, M)
        d2_ju = pairwise_sq_dist(u_p, pix) / self.pixel_sigma ** 2         # (M, P)
        for kind, li, lc in zip(self.blocks, self.img_layers, self.cloud_layers):
            if kind == "self":
                fi = li(fi, fi, pe_pix, pe_pix)
                fc = lc(fc, fc, pe_q, pe_q)
            else:                                                          # patch near y_i, point near u_j
                fi = li(fi, fc, pe_y, pe_q, d2=d2_iy)
                fc = lc(fc, fi, pe_u, pe_pix, d2=d2_ju)
        mi = self.match_img(fi) / math.sqrt(math.sqrt(self.dim))
        mc = self.match_cloud(fc) / math.sqrt(math.sqrt(self.dim))
        gamma = F.softplus(self.keep(fi))                                  # (P, 1)
        return mi @ mc.transpose(0, 1) - gamma * d2_iy

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, img_feats: torch.Tensor, cloud_feats: torch.Tensor,
                img_pixels: torch.Tensor, cloud_xyz: torch.Tensor) -> torch.Tensor:
        s = self.scores(x_t, t, img_feats, cloud_feats, img_pixels, cloud_xyz)
        return sinkhorn_plan(s, self.bin_score, self.iters)


class DiffRegI2C(nn.Module):
    """Backbone + g_theta + single-pass head (training loss only, as in the 3-D model)."""

    def __init__(self, cfg: I2CConfig) -> None:
        super().__init__()
        d = cfg.point.feat_dim
        if cfg.denoiser.feat_dim != d or d % 12 or d % cfg.denoiser.num_heads or d % cfg.fusion.num_heads:
            raise ValueError("feat_dim must match across point/denoiser, be divisible by 12 (2-D and 3-D RoPE) "
                             "and by the head counts")
        self.backbone = I2CBackbone(cfg)
        self.denoiser = I2CDenoiserStep(cfg)
        self.single_pass = SinglePassHead(d, cfg.matching.sinkhorn_iterations, cfg.matching.init_bin_score)
        # training-only auxiliary head on the fused patch features (not exported): log-depth of the patch and
        # the rotation-invariant shape features (point_feats) of its matched superpoint
        self.aux = nn.Linear(d, 5)

    def warm_start_points(self, pc2pc_state: dict[str, torch.Tensor], blocks: tuple[str, ...]) -> list[str]:
        """Copy the rigid model's point encoder, geometric embedding and geometric self-attention layers
        (``blocks``: the rigid backbone's block kinds) into the cloud branch -> the names copied."""
        own = self.backbone.state_dict()
        new: dict[str, torch.Tensor] = {}
        for k, v in pc2pc_state.items():
            if k.startswith("backbone.encoder.") or k.startswith("backbone.geo."):
                new[k[len("backbone."):]] = v
            elif k.startswith("backbone.layers."):
                i = int(k.split(".")[2])
                if i < len(blocks) and i < len(self.backbone.blocks) and blocks[i] == self.backbone.blocks[i] == "self":
                    new["cloud_layers." + k[len("backbone.layers."):]] = v
        copied = [k for k, v in new.items() if k in own and own[k].shape == v.shape]
        self.backbone.load_state_dict({**own, **{k: new[k] for k in copied}})
        return copied


def image_tensor(image: np.ndarray) -> torch.Tensor:
    """(H, W, 3) float RGB in [0, 1] (or uint8) -> the backbone's (1, 3, H, W) float32."""
    x = image.astype(np.float32) / (255.0 if image.dtype == np.uint8 else 1.0)
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None]
