"""Train the monocular depth net of the RGB-only image-to-cloud route (``models/depth.py``, issue #5) on CPU.

    python -m models.train_depth --threads 1                 # render the cache, train, checkpoint
    python -m models.train_depth --threads 1 --resume        # continue from runs/depth/last.pt

Data: ``--rooms`` procedural rooms of ``models.data.rgbd`` (training seeds 0..), ``--views`` rendered views each
(view 0 = the image-to-cloud query camera of the seed), clean depth targets (``models.data.mono_dataset``).
Validation: rooms 95,000.. (training range, never drawn for training, never the held-out TEST_SEEDS the
benchmark uses), their query view only.

Loss, in log depth at half resolution over valid pixels (e = predicted - true log depth):
    mean |e|  +  grad_weight * sum over scales 1, 2, 4 of mean |d/dx e| + |d/dy e|
The first term fixes the metric scale (the service still fits one scale factor, see
``service.pipeline.image_to_cloud``), the second (scale-invariant gradient matching, as MiDaS) keeps edges and
planes sharp, which is what the rigid registration of the lifted cloud needs.

Metrics: AbsRel (mean |d - d*| / d*), delta < 1.25, and the median ratio d / d* (how far the metric scale is off).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from models.config import MonoDepthConfig, tiny_depth_config
from models.data.mono_dataset import MonoSampler, build_cache
from models.data.rgbd import TRAIN_SEEDS, intrinsics
from models.depth import MonoDepthNet, ray_grid
from models.train import (add_run_args, final_checkpoint, optimizer_step, publish_checkpoint, save_checkpoint,
                          update_ema, warmup_cosine_lr)

ROOT = Path(__file__).resolve().parents[1]
VAL_SEEDS = range(95_000, 95_000 + 200)


def half_log_target(depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 1, H, W) metres, 0 = invalid -> half-resolution mean log depth and its mask (all 4 pixels valid)."""
    valid = (depth > 0).float()
    logd = torch.log(depth.clamp_min(1e-3)) * valid
    n = F.avg_pool2d(valid, 2)
    mask = n > 0.999
    return torch.where(mask, F.avg_pool2d(logd, 2) / n.clamp_min(1e-6), torch.zeros_like(n)), mask


def depth_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, grad_weight: float
               ) -> tuple[torch.Tensor, dict[str, float]]:
    """pred / target (B, 1, h, w) log depth, mask bool -> loss and its parts."""
    m = mask.float()
    e = (pred - target) * m
    l1 = e.abs().sum() / m.sum().clamp_min(1.0)
    lg = pred.new_zeros(())
    for s in (1, 2, 4):
        if s > 1:
            es, ms = F.avg_pool2d(e, s), F.avg_pool2d(m, s)
            ms = (ms > 0.999).float()
            es = es * ms
        else:
            es, ms = e, m
        gx = (es[..., :, 1:] - es[..., :, :-1]).abs() * ms[..., :, 1:] * ms[..., :, :-1]
        gy = (es[..., 1:, :] - es[..., :-1, :]).abs() * ms[..., 1:, :] * ms[..., :-1, :]
        lg = lg + (gx.sum() + gy.sum()) / ms.sum().clamp_min(1.0)
    return l1 + grad_weight * lg, {"l1": float(l1.detach()), "grad": float(lg.detach())}


@torch.no_grad()
def evaluate(model: MonoDepthNet, images: torch.Tensor, depths: torch.Tensor, rays: torch.Tensor) -> dict[str, float]:
    model.eval()
    pred = torch.cat([model(images[i:i + 16], rays.expand(len(images[i:i + 16]), -1, -1, -1))
                      for i in range(0, len(images), 16)])
    model.train()
    ok = depths > 0
    d, g = pred[ok], depths[ok]
    ratio = torch.stack([torch.median(pred[i][ok[i]] / depths[i][ok[i]]) for i in range(len(images))])
    return {"abs_rel": float(((d - g).abs() / g).mean()),
            "delta_1.25": float((torch.maximum(d / g, g / d) < 1.25).float().mean()),
            "median_scale_ratio": float(ratio.median()),
            "abs_rel_scaled": float(torch.cat([((pred[i][ok[i]] / ratio[i] - depths[i][ok[i]]).abs()
                                                / depths[i][ok[i]]) for i in range(len(images))]).mean())}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--name", default="depth", help="run folder under runs/")
    ap.add_argument("--rooms", type=int, default=2000)
    ap.add_argument("--views", type=int, default=4, help="rendered views per room")
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--batch", type=int, default=12)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--grad-weight", type=float, default=0.5)
    ap.add_argument("--val-rooms", type=int, default=100)
    ap.add_argument("--val-every", type=int, default=1000)
    ap.add_argument("--version", default=None, help="model version written into the checkpoint's config")
    add_run_args(ap, "rendering the cache")
    args = ap.parse_args(argv)

    torch.set_num_threads(args.threads or (os.cpu_count() or 1))
    cfg = tiny_depth_config() if args.tiny else MonoDepthConfig()
    if args.version is not None:
        cfg = dataclasses.replace(cfg, version=args.version)
    final = final_checkpoint(args.out, cfg, args.overwrite)
    size = f"{cfg.width}x{cfg.height}"
    files = build_cache(range(TRAIN_SEEDS.start, TRAIN_SEEDS.start + args.rooms), args.views, cfg.width, cfg.height,
                        cfg.min_depth, cfg.max_depth, args.cache / f"depth-train-{size}-v{args.views}", args.workers)
    vfiles = build_cache(VAL_SEEDS[:args.val_rooms], 1, cfg.width, cfg.height, cfg.min_depth, cfg.max_depth,
                         args.cache / f"depth-val-{size}", args.workers)
    train = MonoSampler(files)
    vi, vd = MonoSampler(vfiles).batch(np.random.default_rng(0), 0, augment=False,
                                       index=np.arange(len(vfiles)))
    val = (torch.from_numpy(vi), torch.from_numpy(vd))
    k = intrinsics(cfg.width, cfg.height)
    rays = ray_grid(cfg.width, cfg.height, k[0, 0], k[1, 1], k[0, 2], k[1, 2])
    print(f"{len(train)} training views from {args.rooms} rooms, {len(vfiles)} validation views")

    torch.manual_seed(0)
    model = MonoDepthNet(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    run_dir = ROOT / "runs" / args.name
    start, last = 0, run_dir / "last.pt"
    if args.resume and last.exists():
        ck = torch.load(last, map_location="cpu", weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        start = int(ck["step"])
    model.train()
    rng = np.random.default_rng(start)
    run_dir.mkdir(parents=True, exist_ok=True)
    log = (run_dir / "log.jsonl").open("a")
    bar = tqdm(range(start, args.steps), initial=start, total=args.steps, desc="train depth", unit="step",
               dynamic_ncols=True, mininterval=5.0)
    ema: dict[str, float] = {}
    t0 = time.time()
    for step in bar:
        lr = warmup_cosine_lr(step, args.lr, args.warmup, args.steps)
        for gp in opt.param_groups:
            gp["lr"] = lr
        x, d = train.batch(rng, args.batch)
        target, mask = half_log_target(torch.from_numpy(d))
        pred = model.log_depth_half(torch.from_numpy(x), rays.expand(len(x), -1, -1, -1))
        loss, parts = depth_loss(pred, target, mask, args.grad_weight)
        optimizer_step(opt, loss, model.parameters())
        update_ema(ema, parts)
        bar.set_postfix({key: f"{v:.3f}" for key, v in ema.items()}, refresh=False)
        if (step + 1) % 50 == 0:
            log.write(json.dumps({"step": step + 1, "lr": lr, "elapsed_s": time.time() - t0, **ema}) + "\n")
            log.flush()
        if (step + 1) % args.ckpt_every == 0 or step + 1 == args.steps:
            save_checkpoint(last, model, opt, step + 1, cfg, {})
        if (step + 1) % args.val_every == 0 or step + 1 == args.steps:
            metrics = evaluate(model, *val, rays)
            bar.write(f"step {step + 1}: validation {json.dumps({key: round(v, 4) for key, v in metrics.items()})}")
            log.write(json.dumps({"step": step + 1, "val": metrics}) + "\n")
            log.flush()
    publish_checkpoint(last, final)
    (final.with_suffix(".train-log.jsonl")).write_text((run_dir / "log.jsonl").read_text())


if __name__ == "__main__":
    main()
