"""Where does the RGB-only route "matching" fail? Its held-out recall by how much of the image the cloud covers
(issue #5). Reads results files of bench/image_to_cloud.py; runs nothing.

    python bench/i2c_overlap_breakdown.py \
        --results bench/results/image_to_cloud.json --results bench/results/image_to_cloud-fresh-rgb.json
        # -> bench/results/i2c_overlap_breakdown.json and .png

``overlap`` is the benchmark's per-view figure (models.data.rgbd: the fraction of the view's valid pixels whose
back-projected point has a cloud point within 0.0375 m under the ground truth). The views of all the given files are pooled (the synthetic split only: the real 7-Scenes
clouds have no colours, so route matching is not run on them).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import pyplot, write_results  # noqa: E402

BINS = ((0.0, 0.3), (0.3, 0.5), (0.5, 0.7), (0.7, 1.0))
METHOD = "diffreg_rgb_matching"
SPLIT = "synthetic_640x480"


def breakdown(files: list[dict[str, Any]], rmse_max: float = 0.1) -> list[dict[str, Any]]:
    """Per overlap bin [lo, hi) (the last one closed): views, right (RMSE < ``rmse_max``), recall."""
    views = [(float(p["overlap"]), float(p[METHOD]["rmse"]) < rmse_max)
             for f in files for p in f["per_pair"].get(SPLIT, []) if METHOD in p and p.get("overlap") is not None]
    out = []
    for i, (lo, hi) in enumerate(BINS):
        last = i == len(BINS) - 1
        got = [r for o, r in views if lo <= o and (o <= hi if last else o < hi)]
        out.append({"overlap": [lo, hi], "views": len(got), "right": int(sum(got)),
                    "recall": sum(got) / len(got) if got else None})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results", type=Path, action="append", required=True, help="a bench/image_to_cloud.py JSON")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "i2c_overlap_breakdown.json")
    args = ap.parse_args()
    files = [json.loads(p.read_text()) for p in args.results]
    models = sorted({json.dumps(f["meta"].get("i2c_model")) for f in files})
    if len(models) != 1:
        ap.error(f"the files measured different i2c models: {models}")
    rows = breakdown(files)
    results = {"bins": rows, "meta": {
        "results": [str(p.resolve().relative_to(ROOT) if p.resolve().is_relative_to(ROOT) else p) for p in args.results],
        "i2c_model": files[0]["meta"].get("i2c_model"), "criteria": "right: RMSE < 0.1 m over the cloud points",
        "command": "python bench/i2c_overlap_breakdown.py " + " ".join(sys.argv[1:])}}
    for r in rows:
        rec = "-" if r["recall"] is None else f"{100 * r['recall']:.0f} %"
        print(f"overlap {r['overlap'][0]:.1f}-{r['overlap'][1]:.1f}: {r['right']}/{r['views']} ({rec})")
    write_results(results, args.out, plot)


def plot(results: dict[str, Any], path: Path) -> None:
    plt = pyplot()
    if plt is None:
        return
    rows = results["bins"]
    fig, ax = plt.subplots(figsize=(6, 3.4))
    x = range(len(rows))
    ax.bar(x, [100.0 * (r["recall"] or 0.0) for r in rows], color="tab:blue")
    for i, r in enumerate(rows):
        ax.text(i, 100.0 * (r["recall"] or 0.0) + 1, f"{r['right']}/{r['views']}", ha="center", fontsize=8)
    ax.set_xticks(list(x), [f"{r['overlap'][0]:.1f}-{r['overlap'][1]:.1f}" for r in rows])
    ax.set_xlabel("overlap (share of the view the cloud covers)")
    ax.set_ylabel("% right (RMSE < 0.1 m)")
    ax.set_ylim(0, 105)
    m = results["meta"]["i2c_model"] or {}
    ax.set_title(f"RGB-only route matching ({m.get('model_name')} {m.get('version')}), held-out views", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
