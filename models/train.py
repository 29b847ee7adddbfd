"""Train a Diff-Reg model on CPU: rigid (pc2pc, procedural indoor scans) or non-rigid (deforming shapes).

    python -m models.train                       # the committed model: generate data, train, checkpoint
    python -m models.train --variant nonrigid --init models/checkpoints/diffreg-pc2pc-0.2.0.pt
    python -m models.train --resume              # continue from runs/<name>/last.pt
    torchrun --nproc_per_node 2 -m models.train  # DDP (gloo), one process per core

One step = one pair: backbone once, E_0 from mutual-NN superpoints, t ~ U{0..T-1}, E_t = q(E_t | E_0)
with the rigid noise, g_theta predicts E_0 (x0 prediction), loss = focal(x0_pred, E_0) + focal(single-pass
plan, E_0) (paper: L_simple + L_M). Validation runs the full DDIM sampler (torch) and the service's NumPy
RANSAC on held-out pairs and reports registration recall.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm import tqdm

from models.config import DiffRegConfig
from models.data.dataset import PairSampler, TrainPair, build_cache
from models.data.synthetic import TRAIN_SEEDS
from models.diffusion import ddim_sample, make_noise, q_sample
from models.losses import focal_loss, matching_nce
from models.model import DiffReg
from models.schedule import alpha_bar_schedule, inference_timesteps
from models.sinkhorn import sinkhorn_plan
from service.pipeline.pose import extract_correspondences, ransac_rigid, rotation_error_deg

ROOT = Path(__file__).resolve().parents[1]
VAL_SEEDS = range(TRAIN_SEEDS.stop - 1000, TRAIN_SEEDS.stop - 1000 + 12)   # disjoint from training scenes


def pair_tensors(p: TrainPair) -> dict[str, torch.Tensor]:
    """NumPy pair -> the backbone/denoiser input tensors and E_0 (N, M)."""
    n, m = len(p.src.points_c), len(p.ref.points_c)
    gt = torch.zeros(n, m)
    if len(p.matches):
        gt[torch.from_numpy(p.matches[:, 0]), torch.from_numpy(p.matches[:, 1])] = 1.0
    return {
        "src_patch": torch.from_numpy(p.src.patch_feats), "src_point": torch.from_numpy(p.src.point_feats),
        "src_xyz": torch.from_numpy(p.src.points_c), "src_normals": torch.from_numpy(p.src.normals_c),
        "ref_patch": torch.from_numpy(p.ref.patch_feats), "ref_point": torch.from_numpy(p.ref.point_feats),
        "ref_xyz": torch.from_numpy(p.ref.points_c), "ref_normals": torch.from_numpy(p.ref.normals_c),
        "gt": gt, "matches": torch.from_numpy(p.matches.astype(np.int64)).reshape(-1, 2),
    }


def backbone_args(b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
    """The backbone's positional arguments, in the order of export.graphs.BACKBONE_INPUTS."""
    return tuple(b[k] for k in ("src_patch", "src_point", "src_xyz", "src_normals",
                                "ref_patch", "ref_point", "ref_xyz", "ref_normals"))


class TrainStep(nn.Module):
    """The whole training forward as one module, so DDP sees a single forward per step."""

    def __init__(self, model: DiffReg, alpha_bar: np.ndarray, noise_scale: float, noise: str = "rigid",
                 rollout: float = 0.0, nce_weight: float = 0.2) -> None:
        super().__init__()
        self.model, self.alpha_bar, self.noise_scale, self.noise = model, alpha_bar, noise_scale, noise
        self.rollout, self.nce_weight = rollout, nce_weight

    def forward(self, b: dict[str, torch.Tensor], t: int, g: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
        m = self.model
        fs, fr = m.backbone(*backbone_args(b))
        gt = b["gt"]
        scores = m.single_pass.scores(fs, fr)
        single = sinkhorn_plan(scores, m.single_pass.bin_score, m.single_pass.iters)
        # Exposure bias: at inference, x_t of every step after the first is noised from the model's own previous
        # x0 estimate (a plan with outliers), never from E_0; trained on q(x_t | E_0) alone, g_theta learns that
        # at small t the warp read off x_t is nearly exact and trusts it, so more DDIM steps made answers worse
        # (bench/steps.py). With probability ``rollout`` the noised matrix is the model's own single-pass plan
        # (detached) instead of E_0; the target stays E_0.
        x_src = single.detach() if self.rollout and float(torch.rand(1, generator=g)) < self.rollout else gt
        x_t = q_sample(x_src, t, self.alpha_bar, make_noise(self.noise, tuple(gt.shape), g, self.noise_scale))
        x0, _ = m.denoiser(x_t, torch.tensor([float(t)]), fs, fr, b["src_xyz"], b["ref_xyz"])
        l_diff = focal_loss(x0, gt)
        l_single = focal_loss(single, gt)
        l_nce = matching_nce(scores, b["matches"])
        return l_diff + l_single + self.nce_weight * l_nce, {"l_diff": l_diff.item(), "l_single": l_single.item(),
                                                             "l_nce": l_nce.item()}


@torch.no_grad()
def final_plan(model: DiffReg, p: TrainPair, cfg: DiffRegConfig, num_steps: int, seed: int = 0) -> np.ndarray:
    """Torch reference DDIM sampling: pair -> the last x0_pred (N, M)."""
    b = pair_tensors(p)
    fs, fr = model.backbone(*backbone_args(b))
    ab = alpha_bar_schedule(cfg.diffusion.num_train_timesteps, cfg.diffusion.beta_schedule, cfg.diffusion.cosine_s)

    def step(x: torch.Tensor, t: int) -> torch.Tensor:
        return model.denoiser(x, torch.tensor([float(t)]), fs, fr, b["src_xyz"], b["ref_xyz"])[0]

    _, x0 = ddim_sample(step, tuple(b["gt"].shape), ab, inference_timesteps(num_steps, cfg.diffusion.num_train_timesteps),
                        cfg.matching.noise_scale, seed, noise=cfg.matching.noise)
    return x0.numpy()


def register_pair(model: DiffReg, p: TrainPair, cfg: DiffRegConfig, num_steps: int, seed: int = 0) -> np.ndarray:
    """Torch reference inference (validation and parity): pair -> transform_src_to_ref (4, 4)."""
    corr = extract_correspondences(final_plan(model, p, cfg, num_steps, seed), cfg.pose.min_confidence)
    if len(corr) < 3:
        return np.eye(4)
    s = p.src.points_c[corr[:, 0].astype(int)].astype(np.float64)
    r = p.ref.points_c[corr[:, 1].astype(int)].astype(np.float64)
    res = ransac_rigid(s, r, corr[:, 2], cfg.pose.inlier_threshold, cfg.pose.ransac_iterations, np.random.default_rng(seed))
    return res.transform_src_to_ref


def evaluate_nonrigid(model: DiffReg, pairs: list[TrainPair], cfg: DiffRegConfig, num_steps: int,
                      inlier_radius: float = 0.04) -> dict[str, float]:
    """Superpoint-level inlier ratio of the mutual-max correspondences above the flow threshold, and their
    number per pair (a quick proxy of the 4DMatch IR; bench/nonrigid.py measures the real metrics)."""
    model.eval()
    irs, counts = [], []
    for p in pairs:
        corr = extract_correspondences(final_plan(model, p, cfg, num_steps), cfg.flow.match_threshold)
        counts.append(len(corr))
        if len(corr) and p.src_warped is not None:
            i, j = corr[:, 0].astype(int), corr[:, 1].astype(int)
            irs.append(float(np.mean(np.linalg.norm(p.src_warped[i] - p.ref.points_c[j], axis=1) < inlier_radius)))
        else:
            irs.append(0.0)
    model.train()
    return {"ir": float(np.mean(irs)), "median_correspondences": float(np.median(counts))}


def evaluate(model: DiffReg, pairs: list[TrainPair], cfg: DiffRegConfig, num_steps: int) -> dict[str, float]:
    """Registration recall (RRE < 15 deg, RTE < 0.3 m) and median errors on fixed pairs."""
    if cfg.variant == "nonrigid":
        return evaluate_nonrigid(model, pairs, cfg, num_steps)
    model.eval()
    rre, rte = [], []
    for p in pairs:
        est = register_pair(model, p, cfg, num_steps)
        rre.append(rotation_error_deg(est[:3, :3], p.transform_src_to_ref[:3, :3]))
        rte.append(float(np.linalg.norm(est[:3, 3] - p.transform_src_to_ref[:3, 3])))
    model.train()
    ok = [(a < 15 and b < 0.3) for a, b in zip(rre, rte)]
    return {"recall": float(np.mean(ok)), "median_rre": float(np.median(rre)), "median_rte": float(np.median(rte))}


def save_checkpoint(path: Path, model: nn.Module, opt: torch.optim.Optimizer, step: int, cfg: Any,
                    extra: dict[str, Any]) -> None:
    """Atomic write: model weights, optimiser, step and the config dict (any variant)."""
    _atomic_save({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step,
                  "config": cfg.to_dict(), **extra}, path)


def _atomic_save(obj: dict[str, Any], path: Path) -> None:
    """torch.save to a temporary file beside ``path``, then rename: a reader never sees half a checkpoint."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def final_checkpoint(out: Path, cfg: Any, overwrite: bool) -> Path:
    """Where the run's final checkpoint goes (<out>/<model>-<version>.pt). Checked before training starts: an
    existing file (such as the committed checkpoint under models/checkpoints) is only replaced with --overwrite,
    so an experiment cannot silently overwrite the model the artifacts were exported from."""
    final = out / f"{cfg.model_name}-{cfg.version}.pt"
    if final.exists() and not overwrite:
        raise SystemExit(f"{final} exists: pass --out <folder> for an experiment, or --overwrite to replace it")
    return final


def publish_checkpoint(last: Path, final: Path) -> None:
    """runs/<name>/last.pt -> the final checkpoint (weights, step and config; no optimiser), atomically."""
    ck = torch.load(last, map_location="cpu", weights_only=False)
    _atomic_save({"model": ck["model"], "step": ck["step"], "config": ck["config"]}, final)
    print(f"wrote {final}")


def optimizer_step(opt: torch.optim.Optimizer, loss: torch.Tensor, params: Any, clip: float = 1.0) -> None:
    """One update of every trainer: zero the gradients, backward, clip their norm to ``clip``, step."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, clip)
    opt.step()


def update_ema(ema: dict[str, float], parts: dict[str, float]) -> None:
    """The progress bar's and log's smoothed loss parts (0.98 old + 0.02 new), in place; a new part starts at
    its value."""
    for k, v in parts.items():
        ema[k] = v if k not in ema else 0.98 * ema[k] + 0.02 * v


def add_run_args(ap: argparse.ArgumentParser, cache_help: str) -> None:
    """The options the image trainers (train_i2c, train_depth) share: checkpoints, resume, threads, the cache
    and where the final checkpoint goes."""
    ap.add_argument("--ckpt-every", type=int, default=250)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: all cores)")
    ap.add_argument("--workers", type=int, default=1, help=f"processes {cache_help}")
    ap.add_argument("--cache", type=Path, default=ROOT / "cache")
    ap.add_argument("--out", type=Path, default=ROOT / "models" / "checkpoints", help="final checkpoint folder")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing final checkpoint in --out")
    ap.add_argument("--tiny", action="store_true", help="tiny config (smoke tests)")


def warmup_cosine_lr(step: int, lr: float, warmup: int, total: int) -> float:
    """Linear warm-up over ``warmup`` steps, then a cosine decay to ~0 at ``total`` (+ a 1e-5 floor)."""
    if step < warmup:
        return lr * (step + 1) / warmup
    return lr * 0.5 * (1 + math.cos(math.pi * (step - warmup) / max(1, total - warmup))) + 1e-5


def warm_start(model: nn.Module, state: dict[str, torch.Tensor]) -> list[str]:
    """--init: copy every tensor of ``state`` whose name and shape match ``model``; returns the names left at
    their initialisation. Only the input layers differ between feature sets (the encoder's first Linear and the
    pairwise embedding's), so a "ppf" checkpoint warm-starts an "oriented" model everywhere else. Any other
    difference (a missing or extra tensor) is an error, as with load_state_dict."""
    own = model.state_dict()
    if set(own) != set(state):
        raise ValueError(f"--init checkpoint does not fit this model: missing {sorted(set(own) - set(state))}, "
                         f"unexpected {sorted(set(state) - set(own))}")
    skipped = [k for k in own if own[k].shape != state[k].shape]
    model.load_state_dict({k: (own[k] if k in skipped else v) for k, v in state.items()})
    return skipped


def load_model(checkpoint: Path, config_cls: Any = DiffRegConfig, model_cls: Any = DiffReg) -> tuple[Any, Any]:
    """Checkpoint -> (model in eval mode, config); other variants pass their config and model classes."""
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    cfg = config_cls.from_dict(ck["config"])
    model = model_cls(cfg)
    model.load_state_dict(ck["model"])
    model.eval()
    return model, cfg


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variant", choices=("pc2pc", "nonrigid"), default="pc2pc",
                    help="pc2pc: rigid indoor scans; nonrigid: deforming shapes (4DMatch-like)")
    ap.add_argument("--name", default=None, help="run folder under runs/ (default: the variant)")
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--scenes", type=int, default=400, help="training scenes (8 fragments each)")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--val-every", type=int, default=1500)
    ap.add_argument("--val-steps", type=int, default=10, help="DDIM steps in validation")
    ap.add_argument("--ckpt-every", type=int, default=250)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--init", type=Path, default=None,
                    help="warm start: model weights from this checkpoint (fresh optimiser and LR schedule)")
    ap.add_argument("--warmup", type=int, default=300, help="linear LR warm-up steps")
    ap.add_argument("--nce-weight", type=float, default=0.2,
                    help="weight of the descriptor cross-entropy (l_nce) in the loss; every committed model: 0.2")
    ap.add_argument("--rollout", type=float, default=0.0,
                    help="probability of noising the model's own single-pass plan instead of E_0 (see TrainStep)")
    ap.add_argument("--bin-weights", type=float, nargs=3, default=None, metavar=("W_10_30", "W_30_60", "W_60_100"),
                    help="rigid: how often pairs of 10-30 / 30-60 / 60-100 %% overlap are drawn (default: equally)")
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: cores / world size)")
    ap.add_argument("--cache", type=Path, default=ROOT / "cache")
    ap.add_argument("--out", type=Path, default=ROOT / "models" / "checkpoints", help="final checkpoint folder")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing final checkpoint in --out")
    ap.add_argument("--tiny", action="store_true", help="tiny config (smoke tests)")
    ap.add_argument("--version", default=None, help="model version written to the checkpoint (default: the config's)")
    ap.add_argument("--features", choices=("ppf", "oriented"), default=None,
                    help="patch feature set (service.pipeline.preprocess; default: the config's, \"ppf\" for every "
                         "committed model); a set other than ppf caches its data under <cache>/<name>-<set>")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a model config value (JSON), e.g. backbone.feat_dim=144 denoiser.feat_dim=144; "
                         "repeat for each; give them again with --resume. Not preprocess.* (the cache holds "
                         "preprocessed data): use --features")
    args = ap.parse_args(argv)

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1:
        dist.init_process_group("gloo")
    torch.set_num_threads(args.threads or max(1, (os.cpu_count() or 2) // world))
    # Sinkhorn plans of a trained model are full of tiny probabilities; denormal floats made steps 3x slower
    torch.set_flush_denormal(True)
    from models.config import nonrigid_config, tiny_config, tiny_nonrigid_config
    if args.tiny:
        cfg = tiny_nonrigid_config() if args.variant == "nonrigid" else tiny_config()
    else:
        cfg = nonrigid_config() if args.variant == "nonrigid" else DiffRegConfig()
    if args.version:
        cfg = dataclasses.replace(cfg, version=args.version)
    if args.features:
        from models.config import with_features
        cfg = with_features(cfg, args.features)
    if args.set:
        from models.config import with_overrides
        try:
            cfg = with_overrides(cfg, args.set, refused={
                "preprocess": "the cached training data hold preprocessed features",
                "backbone.patch_feat_dim": "it follows the feature set: use --features",
                "backbone.rel_signed": "it follows the feature set: use --features"})
            DiffReg(cfg)   # the model's own checks (feat_dim agreement, divisibility) before any data work
        except (ValueError, TypeError) as e:
            ap.error(str(e))

    def cache_dir(split: str) -> Path:
        """<cache>/<split>, with "-<set>" appended for a feature set other than ppf (the files hold features)."""
        return args.cache / (split if cfg.preprocess.features == "ppf" else f"{split}-{cfg.preprocess.features}")

    run_dir = ROOT / "runs" / (args.name or args.variant)
    final = final_checkpoint(args.out, cfg, args.overwrite)

    # data: rank 0 builds the cache, the others wait for it
    train_seeds = range(TRAIN_SEEDS.start, TRAIN_SEEDS.start + args.scenes)
    train: PairSampler
    val_pairs: list[TrainPair] = []
    if cfg.variant == "nonrigid":
        from models.data.deform_dataset import DeformPairSampler, build_deform_cache
        train_dir, val_dir = cache_dir("deform-train"), cache_dir("deform-val")
        dtrain = build_deform_cache(train_seeds, cfg.preprocess, train_dir, workers=2,
                                    desc="training sequences") if rank == 0 else []
        dval = build_deform_cache(VAL_SEEDS, cfg.preprocess, val_dir, workers=2,
                                  desc="validation sequences") if rank == 0 else []
        if world > 1:
            dist.barrier()
        train = DeformPairSampler(dtrain or build_deform_cache(train_seeds, cfg.preprocess, train_dir),
                                  cfg.preprocess.match_radius)
        if rank == 0:
            val = DeformPairSampler(dval, cfg.preprocess.match_radius)
            val_pairs = val.fixed_pairs(12, 0.15, 0.45) + val.fixed_pairs(12, 0.45, 1.01)
    else:
        train_dir, val_dir = cache_dir("train"), cache_dir("val")
        if rank == 0:
            build_cache(train_seeds, cfg.preprocess, train_dir, workers=2, desc="training scenes")
            build_cache(VAL_SEEDS, cfg.preprocess, val_dir, workers=2, desc="validation scenes")
        if world > 1:
            dist.barrier()
        train = PairSampler([train_dir / f"scene_{s}.npz" for s in train_seeds], cfg.preprocess.match_radius,
                            bin_weights=tuple(args.bin_weights) if args.bin_weights else None)
        if rank == 0:
            val = PairSampler([val_dir / f"scene_{s}.npz" for s in VAL_SEEDS], cfg.preprocess.match_radius)
            val_pairs = val.fixed_pairs(12, 0.1, 0.3) + val.fixed_pairs(12, 0.3, 1.01)

    torch.manual_seed(0)
    model = DiffReg(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    start = 0
    last = run_dir / "last.pt"
    if args.init is not None and not (args.resume and last.exists()):
        skipped = warm_start(model, torch.load(args.init, map_location="cpu", weights_only=False)["model"])
        if skipped and rank == 0:
            print(f"init: {args.init.name}, left at initialisation (shapes differ): {', '.join(skipped)}")
    if args.resume and last.exists():
        ck = torch.load(last, map_location="cpu", weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        start = int(ck["step"])
    ab = alpha_bar_schedule(cfg.diffusion.num_train_timesteps, cfg.diffusion.beta_schedule, cfg.diffusion.cosine_s)
    step_mod: nn.Module = TrainStep(model, ab, cfg.matching.noise_scale, cfg.matching.noise, args.rollout,
                                    args.nce_weight)
    if world > 1:
        step_mod = nn.parallel.DistributedDataParallel(step_mod)

    def lr_at(s: int) -> float:
        return warmup_cosine_lr(s, args.lr, args.warmup, args.steps)

    rng = np.random.default_rng(1000 * rank + start)
    g = torch.Generator().manual_seed(1000 * rank + start)
    run_dir.mkdir(parents=True, exist_ok=True)
    log = (run_dir / "log.jsonl").open("a") if rank == 0 else None
    bar = tqdm(range(start, args.steps), initial=start, total=args.steps, desc="train", disable=rank != 0,
               unit="step", dynamic_ncols=True)
    ema: dict[str, float] = {}
    t0 = time.time()
    for step in bar:
        for gp in opt.param_groups:
            gp["lr"] = lr_at(step)
        pair = train.sample(rng)
        while len(pair.matches) < 3:
            pair = train.sample(rng)
        t = int(rng.integers(cfg.diffusion.num_train_timesteps))
        loss, parts = step_mod(pair_tensors(pair), t, g)
        optimizer_step(opt, loss, model.parameters())
        update_ema(ema, parts)
        if rank != 0:
            continue
        bar.set_postfix({k: f"{v:.4f}" for k, v in ema.items()})
        if (step + 1) % 50 == 0 and log:
            log.write(json.dumps({"step": step + 1, "lr": lr_at(step), "elapsed_s": time.time() - t0, **ema}) + "\n")
            log.flush()
        if (step + 1) % args.ckpt_every == 0 or step + 1 == args.steps:
            save_checkpoint(last, model, opt, step + 1, cfg, {})
        if (step + 1) % args.val_every == 0 or step + 1 == args.steps:
            metrics = evaluate(model, val_pairs, cfg, args.val_steps)
            bar.write(f"step {step + 1}: validation {metrics}")
            if log:
                log.write(json.dumps({"step": step + 1, "val": metrics}) + "\n")
                log.flush()
    if rank == 0:
        publish_checkpoint(last, final)
    if world > 1:
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
