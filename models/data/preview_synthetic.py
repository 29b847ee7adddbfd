"""Write a PNG preview of one synthetic scene: depth frames, a top-down map of all fragments
in world coordinates (one colour per fragment, cameras as white dots) and the pairwise
overlap matrix.

    python -m models.data.preview_synthetic --seed 0 --out /tmp/synthetic_0.png

Uses matplotlib when it is installed; otherwise falls back to a plain numpy + zlib PNG
writer (no extra dependency).
"""

from __future__ import annotations

import argparse
import struct
import zlib

import numpy as np

from models.data.synthetic import (
    CameraModel,
    make_scene,
    make_scene_fragments,
    pair_overlap,
    render_depth,
)

_PALETTE = np.array([
    [230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48], [145, 30, 180],
    [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212], [0, 128, 128], [170, 110, 40],
], dtype=np.uint8)


def write_png(path: str, rgb: np.ndarray) -> None:
    """Minimal RGB PNG writer. rgb: (H, W, 3) uint8."""
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")
    with open(path, "wb") as f:
        f.write(png)


def _gray(img: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(H, W) float with NaN/inf -> (H, W, 3) uint8, invalid shown dark red."""
    ok = np.isfinite(img)
    g = np.zeros(img.shape + (3,), np.uint8)
    v = (255 * (1 - np.clip((img - lo) / (hi - lo), 0, 1))).astype(np.uint8)
    g[ok] = v[ok][:, None]
    g[~ok] = (90, 0, 0)
    return g


def _upscale(img: np.ndarray, s: int) -> np.ndarray:
    return np.repeat(np.repeat(img, s, axis=0), s, axis=1)


def _pad_to(img: np.ndarray, h: int, w: int) -> np.ndarray:
    out = np.full((h, w, 3), 255, np.uint8)
    out[: img.shape[0], : img.shape[1]] = img
    return out


def _topdown(frags: list, room: tuple[float, float, float], px: float = 0.02) -> np.ndarray:
    lx, ly, _ = room
    W, H = int(lx / px) + 20, int(ly / px) + 20
    img = np.full((H, W, 3), 30, np.uint8)
    for k, f in enumerate(frags):
        T = f.T_frag_to_world
        p = f.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        p = p[(p[:, 2] > 0.05) & (p[:, 2] < room[2] - 0.1)]  # drop floor / ceiling
        ij = np.floor(p[:, :2] / px).astype(int) + 10
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
        img[H - 1 - ij[ok, 1], ij[ok, 0]] = _PALETTE[k % len(_PALETTE)]
    for k, f in enumerate(frags):
        c = f.T_frag_to_world[:3, 3]
        fwd = f.T_frag_to_world[:3, 2]
        for s in np.linspace(0, 0.4, 20):
            q = c[:2] + s * fwd[:2] / max(np.linalg.norm(fwd[:2]), 1e-6)
            i, j = int(q[0] / px) + 10, int(q[1] / px) + 10
            if 0 <= i < W and 0 <= j < H:
                img[max(H - 1 - j - 1, 0): H - j + 1, max(i - 1, 0): i + 2] = 255
    return img


def _matrix(m: np.ndarray, cell: int = 24) -> np.ndarray:
    g = (255 * np.clip(m, 0, 1)).astype(np.uint8)
    rgb = np.stack([g, g // 2, 255 - g], axis=-1)
    return _upscale(rgb, cell)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fragments", type=int, default=8)
    ap.add_argument("--out", default="synthetic_preview.png")
    args = ap.parse_args()

    scene = make_scene(args.seed)
    frags = make_scene_fragments(args.seed, args.fragments)
    cam = CameraModel.kinect(4)
    n = len(frags)
    ov = np.eye(n)
    for i in range(n):
        for j in range(n):
            if i != j:
                T = np.linalg.inv(frags[j].T_frag_to_world) @ frags[i].T_frag_to_world
                ov[i, j] = pair_overlap(frags[i].points, frags[j].points, T)
    depths = [render_depth(scene, cam, f.T_frag_to_world) for f in frags]
    print(f"seed {args.seed}: room {np.round(scene.room, 2).tolist()}, {scene.num_primitives} primitives")
    print("points per fragment:", [len(f.points) for f in frags])
    print("overlap matrix (row = src, col = ref):")
    print(np.array2string(ov, precision=2, suppress_small=True))

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        plt = None

    if plt is not None:
        fig = plt.figure(figsize=(16, 9))
        for k, dimg in enumerate(depths[:8]):
            ax = fig.add_subplot(3, 4, k + 1)
            ax.imshow(np.where(np.isfinite(dimg), dimg, np.nan), cmap="viridis", vmin=0.4, vmax=4.0)
            ax.set_title(f"frag {k}: {len(frags[k].points)} pts", fontsize=8)
            ax.axis("off")
        ax = fig.add_subplot(3, 4, (9, 10))
        ax.imshow(_topdown(frags, scene.room))
        ax.set_title("top-down (world), colour = fragment")
        ax.axis("off")
        ax = fig.add_subplot(3, 4, (11, 12))
        im = ax.imshow(ov, vmin=0, vmax=1)
        fig.colorbar(im, ax=ax)
        ax.set_title("overlap (src row, ref col)")
        fig.tight_layout()
        fig.savefig(args.out, dpi=80)
    else:
        tiles = [_upscale(_gray(d, 0.4, 4.0), 2) for d in depths[:8]]
        th, tw = tiles[0].shape[:2]
        rows = [np.concatenate(tiles[r * 4: r * 4 + 4] + [np.full((th, tw, 3), 255, np.uint8)] *
                               (4 - len(tiles[r * 4: r * 4 + 4])), axis=1) for r in range((len(tiles) + 3) // 4)]
        top = np.concatenate(rows, axis=0)
        td, mx = _topdown(frags, scene.room), _matrix(ov)
        h = max(td.shape[0], mx.shape[0])
        bottom = np.concatenate([_pad_to(td, h, td.shape[1]), _pad_to(mx, h, mx.shape[1] + 10)], axis=1)
        w = max(top.shape[1], bottom.shape[1])
        img = np.concatenate([_pad_to(top, top.shape[0] + 10, w), _pad_to(bottom, h, w)], axis=0)
        write_png(args.out, img)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
