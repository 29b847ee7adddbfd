"""Write the benchmark tables into README.md from the committed bench/results/*.json (between markers).

    python bench/report.py      # after bench/rigid.py; README numbers come only from here
"""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NAMES = {"diffreg": "diffreg", "open3d_fpfh_ransac": "Open3D FPFH + RANSAC",
         "open3d_fpfh_ransac_icp": "Open3D FPFH + RANSAC + ICP"}


def fmt(v: object, spec: str) -> str:
    return "–" if v is None else format(v, spec)


def rigid_table(res: dict) -> str:
    rows = ["| split | pairs | method | recall | median RRE (°) | median RTE (m) | RRE / RTE of successes | "
            "inlier ratio | median time (s) |", "|---|---|---|---|---|---|---|---|---|"]
    for split, methods in res["splits"].items():
        for m, s in methods.items():
            rows.append(f"| {split} | {s['pairs']} | {NAMES.get(m, m)} | {100 * s['recall']:.1f} % | "
                        f"{fmt(s['median_rre_deg'], '.2f')} | {fmt(s['median_rte_m'], '.3f')} | "
                        f"{fmt(s['median_rre_deg_ok'], '.2f')} / {fmt(s['median_rte_m_ok'], '.3f')} | "
                        f"{100 * s['mean_inlier_ratio']:.1f} % | {fmt(s['median_time_s'], '.2f')} |")
    meta = res["meta"]
    rows.append("")
    rows.append(f"`{meta['command']}` — model {meta['model']} {meta['version']}, S = {meta['num_steps']} DDIM steps, "
                f"{meta['machine']}; success = {meta['criteria']}. Per-pair numbers: `bench/results/rigid.json`.")
    return "\n".join(rows)


def replace(text: str, key: str, body: str) -> str:
    pat = re.compile(rf"(<!-- bench:{key} -->\n).*?(\n<!-- /bench:{key} -->)", re.S)
    if not pat.search(text):
        sys.exit(f"README has no <!-- bench:{key} --> markers")
    return pat.sub(lambda m: m.group(1) + body + m.group(2), text)


def main() -> None:
    readme = ROOT / "README.md"
    text = readme.read_text()
    rigid = ROOT / "bench" / "results" / "rigid.json"
    if rigid.exists():
        text = replace(text, "rigid", rigid_table(json.loads(rigid.read_text())))
    readme.write_text(text)
    print(f"updated {readme}")


if __name__ == "__main__":
    main()
