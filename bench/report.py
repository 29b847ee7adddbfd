"""Write the benchmark tables into README.md from the committed bench/results/*.json (between markers).

    python bench/report.py      # after the bench scripts; README numbers come only from here
"""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
NAMES = {"diffreg": "diffreg", "open3d_fpfh_ransac": "Open3D FPFH + RANSAC",
         "open3d_fpfh_ransac_icp": "Open3D FPFH + RANSAC + ICP"}


def fmt(v: object, spec: str) -> str:
    return "–" if v is None else format(v, spec)


def rigid_table(res: dict) -> str:
    rows = ["| split | pairs | method | recall | median RRE (°) | median RTE (m) | RRE / RTE of successes | "
            "inlier ratio | median time (s) | failures that fit better than the truth |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for split, methods in res["splits"].items():
        for m, s in methods.items():
            rows.append(f"| {split} | {s['pairs']} | {NAMES.get(m, m)} | {100 * s['recall']:.1f} % | "
                        f"{fmt(s['median_rre_deg'], '.2f')} | {fmt(s['median_rte_m'], '.3f')} | "
                        f"{fmt(s['median_rre_deg_ok'], '.2f')} / {fmt(s['median_rte_m_ok'], '.3f')} | "
                        f"{100 * s['mean_inlier_ratio']:.1f} % | {fmt(s['median_time_s'], '.2f')} | "
                        f"{fmt(s.get('failed_but_fits_better_than_truth'), 'd')} |")
    meta = res["meta"]
    rows.append("")
    rows.append(f"`{meta['command']}` — model {meta['model']} {meta['version']}, S = {meta['num_steps']} DDIM steps, "
                f"{meta['machine']}; success = {meta['criteria']}. Last column: failed pairs whose answer puts at "
                f"least as many source points within 5 cm of the target as the true pose does (by overlap the "
                f"geometry prefers the wrong pose: symmetric or repeated structure). "
                f"Per-pair numbers: `bench/results/rigid.json`.")
    return "\n".join(rows)


def steps_table(res: dict) -> str:
    table = res["results"]
    splits = list(next(iter(table.values()))["splits"])
    rows = ["| K (hypotheses) | S (DDIM steps) | " + " | ".join(f"recall {s}" for s in splits) + " | median time (s) |",
            "|---|---|" + "---|" * len(splits) + "---|"]
    for v in sorted(table.values(), key=lambda v: (v["num_hypotheses"], v["num_steps"])):
        t = max(v["splits"][s]["median_time_s"] for s in splits)
        rows.append(f"| {v['num_hypotheses']} | {v['num_steps']} | " +
                    " | ".join(f"{100 * v['splits'][s]['recall']:.0f} %" for s in splits) + f" | {t:.2f} |")
    m = res["meta"]
    rows += ["", f"`{m['command']}` — model {m['model']} {m['version']}, pairs {m['pairs']}, {m['machine']}, "
             f"{m['ort_threads']} ORT threads; time is the slowest split's median."]
    return "\n".join(rows)


def _peaks(r: dict) -> str:
    p = r.get("peak_rss_mb_by_stage", {})
    return f"{p.get('parse', 0):.0f} / {p.get('preprocess', 0):.0f} / {r['peak_rss_mb']:.0f}"


def scaling_table(res: dict) -> str:
    rows = ["| points per cloud | upload (MB/cloud) | parse | preprocess | backbone | chains (denoise + pose) | refine | "
            "evaluate | total (s) | peak RSS (MB) after parse / preprocess / end | RRE (°) |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        t = dict(r["timings_ms"])
        t.setdefault("chains", t.get("denoise", 0) + t.get("pose", 0))    # results from before "chains" existed
        rows.append(f"| {r['points_per_cloud']:,} | {r['upload_mb_per_cloud']} | " +
                    " | ".join(f"{t.get(k, 0) / 1000:.2f}" for k in ("parse", "preprocess", "backbone", "chains",
                                                                      "refine", "evaluate")) +
                    f" | {r['total_ms_with_parse'] / 1000:.2f} | {_peaks(r)} | {r['rre_deg']:.2f} |")
    m = res["meta"]
    load = f"; load average {m['load_average_at_end'][0]:.1f} at the end" if m.get("load_average_at_end") else ""
    rows += ["", f"`{m['command']}` — {res['rows'][0]['data']}, resampled; {m['machine']}, {m['ort_threads']} ORT "
             f"threads{load}; stage times in seconds, one fresh process per size."]
    return "\n".join(rows)


def trust_table(res: dict) -> str:
    s = res["summary"]
    o = s.get("open3d", {})
    rows = ["| measure | value |", "|---|---|",
            f"| held-out pairs (non-overlapping) | {s['pairs']} ({s['non_overlapping']}) |",
            f"| diffreg correct | {s['diffreg_correct']} |",
            f"| AUROC of `confidence` | {s['auroc_confidence']:.3f} |",
            f"| AUROC of diffreg `fitness` | {s['auroc_diffreg_fitness']:.3f} |"]
    if o:
        rows += [f"| AUROC of Open3D `fitness` (its own answers, {o['correct']} correct) | {o['auroc_fitness']:.3f} |",
                 f"| AUROC of Open3D −`inlier_rmse` | {o['auroc_neg_inlier_rmse']:.3f} |"]
    fr_n, fr_c = s["failed_rate_non_overlapping"], s["failed_rate_correct"]
    rows += [f"| expected calibration error (10 bins) | {s['ece_10_bins']:.3f} |",
             f"| non-overlapping pairs marked `failed` | {fmt(None if fr_n is None else 100 * fr_n, '.1f')} % |",
             f"| correct answers marked `failed` | {fmt(None if fr_c is None else 100 * fr_c, '.1f')} % |",
             f"| status counts | {s['status_counts']} |",
             "", f"`{res['meta']['command']}` — model {res['meta']['model']} {res['meta']['version']}; calibration "
             f"fit on {res['meta']['calibration'].get('pairs')} training-range pairs (thresholds {s['thresholds']})."]
    return "\n".join(rows)


def load_table(res: dict) -> str:
    st, a, r = res["setup"], res["admitted_latency_s"], res["rejected_latency_s"]
    rss = res["rss_mb"]
    rows = ["| measure | value |", "|---|---|",
            f"| clients / limit (workers + queue) | {st['clients']} / {st['max_concurrency']} + {st['max_queue']} |",
            f"| answered (200) | {st['requests_answered']} in {st['wall_s']} s |",
            f"| status counts | {res['status_counts']} |",
            f"| admitted latency p50 / p90 / p99 (s) | {a['p50']:.2f} / {a['p90']:.2f} / {a['p99']:.2f} |",
            f"| p99 / p50 | {res['p99_over_p50']:.2f} |",
            f"| rejected (429/503) latency p50 / p99 (s) | {fmt(r['p50'], '.3f')} / {fmt(r['p99'], '.3f')} |",
            f"| server RSS first 10 % / last 10 % / max (MB) | {rss['first_10pct_mean']:.0f} / "
            f"{rss['last_10pct_mean']:.0f} / {rss['max']:.0f} |",
            f"| 5xx other than 503 | {res['server_5xx_other_than_503']} |",
            "", f"`{st['command']}` — model `{st['model_dir']}`, {st['machine']}, {st['ort_threads']} ORT thread."]
    return "\n".join(rows)


def nonrigid_table(res: dict) -> str:
    names = {"4dmatch": "4DMatch-like (overlap >= 45 %)", "4dlomatch": "4DLoMatch-like (15-45 %)"}
    rows = ["| split | method | IR | NFMR | EPE (m) | AccS | AccR | outliers | correspondences | time (s) |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for split, methods in res["splits"].items():
        for m, v in methods.items():
            rows.append(f"| {names.get(split, split)} ({v['pairs']}) | {m} | {v['ir'] * 100:.1f} % | "
                        f"{v['nfmr'] * 100:.1f} % | {v['epe']:.3f} | {v['acc_s'] * 100:.1f} % | {v['acc_r'] * 100:.1f} % | "
                        f"{v['outlier'] * 100:.1f} % | {v['num_correspondences']:.0f} | {v['median_time_s']:.2f} |")
    kinds = sorted({e["kind"] for rows_ in res["per_pair"].values() for e in rows_})
    methods = list(next(iter(res["splits"].values())))
    rows += ["", "NFMR by shape family (both splits pooled; pairs in brackets):", "",
             "| method | " + " | ".join(f"{k} ({sum(e['kind'] == k for r_ in res['per_pair'].values() for e in r_)})"
                                      for k in kinds) + " |", "|---|" + "---|" * len(kinds)]
    for m in methods:
        vals = []
        for k in kinds:
            v = [e[m]["nfmr"] for r_ in res["per_pair"].values() for e in r_ if e["kind"] == k]
            vals.append(f"{np.mean(v) * 100:.1f} %")
        rows.append(f"| {m} | " + " | ".join(vals) + " |")
    t = res.get("request_timing_50k")
    if t:
        rows += ["", f"`POST /register` with `mode=nonrigid`, {t['source_points']:,}-point source, "
                 f"{t['target_points']:,}-point target, dense flow in the JSON answer ({t['response_mb']:.1f} MB): "
                 f"median {t['median_s']:.2f} s, p90 {t['p90_s']:.2f} s over {t['runs']} runs, "
                 f"{t['ort_threads']} ORT threads."]
    m = res["meta"]
    rows += ["", f"`{m['command']}` — model {m['model']} {m['version']}, {m['machine']}; {m['criteria']}."]
    return "\n".join(rows)


def _rgb_models(m: dict) -> str:
    """The RGB-only models a bench/image_to_cloud.py run measured (runs before the depth route name one)."""
    i2c = f"{m['i2c_model']['model_name']} {m['i2c_model']['version']}" if m.get("i2c_model") else None
    if "depth_model" not in m:
        return f"RGB-only model {i2c or 'none'}, "
    dep = m["depth_model"]
    return ((f"RGB-only route depth (diffreg_rgb) {dep['model_name']} {dep['version']}, " if dep else "")
            + (f"route matching (diffreg_rgb_matching) {i2c}, " if i2c else ""))


def image_to_cloud_table(res: dict) -> str:
    rows = ["| split | method | pairs | recall (RMSE < 0.1 m) | median RMSE (m) | median RRE (°) | median RTE (m) | "
            "inlier ratio | median time (s) |", "|---|---|---|---|---|---|---|---|---|"]
    for split, methods in res["splits"].items():
        for m, v in methods.items():
            if m == "identity":
                continue
            rows.append(f"| {split} | {m} | {v['pairs']} | {v['recall'] * 100:.1f} % | {fmt(v['median_rmse_m'], '.3f')} | "
                        f"{fmt(v['median_rre_deg'], '.2f')} | {fmt(v['median_rte_m'], '.3f')} | "
                        f"{fmt(v['mean_inlier_ratio'] * 100 if v.get('mean_inlier_ratio') is not None else None, '.1f')} % | "
                        f"{fmt(v['median_time_s'], '.2f')} |")
    m = res["meta"]
    notes = "; ".join(m.get("notes", []))
    rows += ["", f"`{m['command']}` — rigid model {m['rigid_model']['model_name']} {m['rigid_model']['version']}, "
             + _rgb_models(m) +
             f"{m['image_size'][0]}x{m['image_size'][1]} images"
             + (f" (synthetic views {m['synthetic_views']})" if "synthetic_views" in m else "")
             + f", {m['cloud_points']:,}-point synthetic clouds, "
             f"{m['ort_threads']} ORT thread(s), {m['machine']}. {m['criteria']}. Times: {m['time']}."
             + (f" Notes: {notes}." if notes else "")]
    return "\n".join(rows)


def steps_diagnosis_table(res: dict, every: int = 5) -> str:
    """Every ``every``-th DDIM step: is the pose g_theta reads off x_t right, and how good is x0_pred,
    at inference vs on training inputs."""
    ts = res["timesteps"]
    idx = list(range(0, len(ts), every)) + ([len(ts) - 1] if (len(ts) - 1) % every else [])
    rows = ["| split | t | warp right: inference | warp right: training input | x0_pred inlier ratio: inference "
            "| x0_pred inlier ratio: training input |", "|---|---|---|---|---|---|"]
    for split, s in res["splits"].items():
        for i in idx:
            rows.append(f"| {split.replace('synthetic_overlap_', 'overlap ').replace('_', '–')} % | {ts[i]} | "
                        f"{100 * s['share_warp_right_inf'][i]:.0f} % | {100 * s['share_warp_right_train'][i]:.0f} % | "
                        f"{s['mean_inf_ir'][i]:.3f} | {s['mean_train_ir'][i]:.3f} |")
    m = res["meta"]
    rows += ["", f"`{m['command']}` — model {m['model']} {m['version']}, one S = {m['num_steps']} chain per pair, "
             f"{res['splits'][next(iter(res['splits']))]['pairs']} held-out pairs per split; warp right = RRE < 15° "
             "and RTE < 0.3 m; inlier = superpoints within 0.1 m under the ground truth."]
    return "\n".join(rows)


def reliability_table(res: dict) -> str:
    sys.path.insert(0, str(ROOT / "bench"))
    from reliability import markdown                                       # the bench's own table
    return markdown(res).strip()


def replace(text: str, key: str, body: str) -> str:
    pat = re.compile(rf"(<!-- bench:{key} -->\n).*?(\n<!-- /bench:{key} -->)", re.S)
    if not pat.search(text):
        sys.exit(f"README has no <!-- bench:{key} --> markers")
    return pat.sub(lambda m: m.group(1) + body + m.group(2), text)


TABLES = (("rigid", rigid_table), ("steps", steps_table), ("scaling", scaling_table), ("trust", trust_table),
          ("load", load_table), ("reliability", reliability_table), ("nonrigid", nonrigid_table),
          ("image_to_cloud", image_to_cloud_table), ("image_to_cloud-fresh", image_to_cloud_table),
          ("image_to_cloud-fresh-rgb", image_to_cloud_table), ("steps_diagnosis", steps_diagnosis_table))


def render(text: str) -> str:
    """README text -> the same text with every table whose results file exists regenerated."""
    for key, fn in TABLES:
        path = ROOT / "bench" / "results" / f"{key}.json"
        if path.exists():
            text = replace(text, key, fn(json.loads(path.read_text())))
    return text


def main() -> None:
    readme = ROOT / "README.md"
    readme.write_text(render(readme.read_text()))
    print(f"updated {readme}")


if __name__ == "__main__":
    main()
