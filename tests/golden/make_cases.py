"""Regenerate tests/golden/tiny/case_000.npz from the torch reference of the tiny random-init model.

    python export/export_onnx.py --tiny-random --out tests/golden/tiny && python tests/golden/make_cases.py

The case holds the inputs (two small clouds, the second a rigid motion of a crop of the first) and the
torch outputs: backbone features and g_theta's outputs along a fixed DDIM trajectory. The golden test
replays the same trajectory with ORT + NumPy and must reproduce them.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from models.config import tiny_config  # noqa: E402
from models.diffusion import ddim_step  # noqa: E402
from models.model import DiffReg  # noqa: E402
from models.schedule import alpha_bar_schedule, inference_timesteps  # noqa: E402
from service.pipeline.ddim import rigid_noise  # noqa: E402
from service.pipeline.preprocess import prepare_cloud  # noqa: E402


def golden_clouds() -> tuple[np.ndarray, np.ndarray]:
    """A deterministic synthetic 'room corner' and a rotated, shifted crop of it: -> (src, ref) float64."""
    rng = np.random.default_rng(7)
    floor = np.c_[rng.uniform(0, 1.2, 1500), rng.uniform(0, 1.2, 1500), np.zeros(1500)]
    wall = np.c_[rng.uniform(0, 1.2, 1000), np.zeros(1000), rng.uniform(0, 0.8, 1000)]
    box = np.c_[rng.uniform(0.3, 0.6, 500), rng.uniform(0.4, 0.7, 500), rng.uniform(0, 0.3, 500)]
    ref = np.concatenate([floor, wall, box]) + rng.normal(0, 0.003, (3000, 3))
    src = ref[ref[:, 0] < 0.9]
    a = 0.4
    r = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return src @ r.T + np.array([0.3, -0.2, 0.1]), ref


def main() -> None:
    gold = ROOT / "tests" / "golden" / "tiny"
    torch.manual_seed(0)
    cfg = tiny_config()
    model = DiffReg(cfg).eval()
    src, ref = golden_clouds()
    pre = cfg.to_dict()["preprocess"]
    s, r = prepare_cloud(src - src.mean(0), pre), prepare_cloud(ref - ref.mean(0), pre)
    ab = alpha_bar_schedule(cfg.diffusion.num_train_timesteps, cfg.diffusion.beta_schedule, cfg.diffusion.cosine_s)
    ts = inference_timesteps(cfg.diffusion.num_inference_steps, cfg.diffusion.num_train_timesteps)
    with torch.no_grad():
        fs, fr = model.backbone(*(torch.from_numpy(a) for a in (s.patch_feats, s.point_feats, s.points_c, s.normals_c,
                                                              r.patch_feats, r.point_feats, r.points_c, r.normals_c)))
        x = torch.from_numpy(rigid_noise(np.random.default_rng(0), (len(s.points_c), len(r.points_c)),
                                         cfg.matching.noise_scale))
        x0s, warps = [], []
        for t, t_prev in zip(ts[:-1], ts[1:]):
            x0, w = model.denoiser(x, torch.tensor([float(t)]), fs, fr, torch.from_numpy(s.points_c),
                                   torch.from_numpy(r.points_c))
            x0s.append(x0.numpy())
            warps.append(w.numpy())
            x = ddim_step(ab, int(t), int(t_prev), x.double(), x0.double()).float()
    np.savez_compressed(gold / "case_000.npz", src=src, ref=ref, src_feats=fs.numpy(), ref_feats=fr.numpy(),
                        x0_pred=np.stack(x0s), warps=np.stack(warps), x_final=x.numpy())
    print(f"wrote {gold / 'case_000.npz'}: N={len(s.points_c)}, M={len(r.points_c)}, steps={len(ts) - 1}")


if __name__ == "__main__":
    main()
