"""A registration as a PNG: source (orange) and target (blue), before and after applying the transformation.

``render_png`` draws two panels side by side with matplotlib's Agg canvas (no pyplot, no global state, so it is
safe to call from worker threads). Both panels look along the target's least-spread principal axis (for a room
scan: from above), so "before" and "after" share one view. Clouds are thinned to ``max_points`` each by a fixed
stride: the same input always gives the same bytes.
"""
from __future__ import annotations

import io

import numpy as np
from numpy.typing import NDArray

SOURCE_COLOR = "#ff7f0e"   # orange
TARGET_COLOR = "#1f77b4"   # blue
BACKGROUND = "#ffffff"
MAX_POINTS = 20_000


def _as_cloud(a: object, name: str) -> NDArray[np.float64]:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0:
        raise ValueError(f"{name} must be a non-empty (N, 3) array, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} has non-finite coordinates")
    return arr


def thin(points: NDArray[np.float64], max_points: int = MAX_POINTS) -> NDArray[np.float64]:
    """Every k-th point so that at most ``max_points`` remain (deterministic)."""
    step = max(1, -(-len(points) // max(1, max_points)))
    return points[::step]


def view_axes(points: NDArray[np.float64]) -> NDArray[np.float64]:
    """(3, 2): the two most-spread principal axes of ``points`` (the view looks along the third one)."""
    centred = points - points.mean(0)
    if len(points) < 3:
        return np.eye(3)[:, :2]
    _, vecs = np.linalg.eigh(centred.T @ centred)       # ascending eigenvalues
    axes = vecs[:, [2, 1]]
    # eigenvectors have no sign: fix one so the picture does not depend on LAPACK's choice
    for j in range(2):
        k = int(np.argmax(np.abs(axes[:, j])))
        if axes[k, j] < 0:
            axes[:, j] = -axes[:, j]
    return axes


def render_png(source: NDArray[np.floating], target: NDArray[np.floating], transformation: NDArray[np.floating],
               width: int = 800, height: int = 600, *, max_points: int = MAX_POINTS) -> bytes:
    """PNG bytes (``width`` x ``height`` pixels): "before" (source as given) and "after" (source moved by
    ``transformation``, 4x4, source -> target frame) next to the target."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    src, ref = _as_cloud(source, "source"), _as_cloud(target, "target")
    t = np.asarray(transformation, dtype=np.float64)
    if t.shape != (4, 4) or not np.isfinite(t).all():
        raise ValueError(f"transformation must be a finite 4x4 matrix, got shape {t.shape}")
    if not (16 <= int(width) <= 8192 and 16 <= int(height) <= 8192):
        raise ValueError(f"image size {width}x{height} is out of range (16..8192)")
    src, ref = thin(src, max_points), thin(ref, max_points)
    moved = src @ t[:3, :3].T + t[:3, 3]
    axes = view_axes(ref)
    origin = ref.mean(0)
    p_ref, p_src, p_moved = ((c - origin) @ axes for c in (ref, src, moved))

    dpi = 100
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi, facecolor=BACKGROUND)
    FigureCanvasAgg(fig)
    size = max(0.5, min(4.0, 12000.0 / max(len(p_ref) + len(p_src), 1)))   # marker area: smaller when dense
    panels = (("before", p_src), ("after", p_moved))
    for i, (title, p) in enumerate(panels):
        ax = fig.add_subplot(1, 2, i + 1)
        ax.set_facecolor(BACKGROUND)
        ax.scatter(p_ref[:, 0], p_ref[:, 1], s=size, c=TARGET_COLOR, marker="o", linewidths=0, alpha=0.7,
                   label=f"target ({len(ref)} shown)")
        ax.scatter(p[:, 0], p[:, 1], s=size, c=SOURCE_COLOR, marker="o", linewidths=0, alpha=0.7,
                   label=f"source ({len(src)} shown)")
        ax.set_title(title)
        ax.set_aspect("equal", adjustable="datalim")
        ax.tick_params(labelsize=7)
        ax.set_xlabel("m", fontsize=7)
        if i == 0:
            ax.legend(loc="upper left", fontsize=7, markerscale=max(1.0, 3.0 / size ** 0.5), framealpha=0.8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, facecolor=BACKGROUND, metadata={"Software": None})
    return buf.getvalue()
