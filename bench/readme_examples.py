"""Print the README's example responses: real answers of the committed models, in the README's cut-down layout.

    python bench/readme_examples.py            # all four; paste each block under its README heading

* rigid: the curl example of "Example" (real 3DMatch pair cloud_bin_1 -> cloud_bin_0, as uploaded);
* image_to_cloud: the RGB-D example of "Image-to-cloud mode" (real 7-Scenes frame 250 with its depth);
* reasons: the `trust_reasons` of two different synthetic rooms (Trust; pinned in tests/service/test_trust.py);
* nonrigid: the example of "Non-rigid mode" (the first held-out 4DMatch-like pair of bench/nonrigid.py), with the
  flow's end-point error against the ground truth.

Each is a POST /register through the FastAPI app in process (what `make serve` runs), with the pose error
against the ground truth where there is one. The real data is read from ../shared/data/real (never copied).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.image_to_cloud import _ply, make_client  # noqa: E402
from service.pipeline.pose import rotation_error_deg  # noqa: E402
from service.settings import DEFAULT_I2C_MODEL_DIR, DEFAULT_MODEL_DIR, DEFAULT_NONRIGID_MODEL_DIR  # noqa: E402

REAL = ROOT.parent / "shared" / "data" / "real"
MODEL, NONRIGID, I2C = DEFAULT_MODEL_DIR, DEFAULT_NONRIGID_MODEL_DIR, DEFAULT_I2C_MODEL_DIR   # what `make serve` loads


def layout(body: dict[str, Any], rows: int = 3) -> str:
    """The README's layout: one key per line, matrices row by row, long row lists cut to ``rows`` rows,
    each hypothesis on one line with its first matrix row."""
    out = ["{"]
    items = list(body.items())
    for i, (k, v) in enumerate(items):
        end = "," if i < len(items) - 1 else ""
        if k == "transformation":
            out.append(f' "{k}": [')
            out += [f"  {json.dumps(r)}" + ("," if j < len(v) - 1 else "") for j, r in enumerate(v)]
            out.append(f" ]{end}")
        elif k == "hypotheses":
            out.append(f' "{k}": [')
            for j, h in enumerate(v):
                cut = {**h, "transformation": "@@"}
                line = json.dumps(cut).replace('"@@"', f"[{json.dumps(h['transformation'][0])}, ...]")
                out.append(f"  {line}" + ("," if j < len(v) - 1 else ""))
            out.append(f" ]{end}")
        elif isinstance(v, list) and len(v) > rows and all(isinstance(r, list) for r in v):
            shown = ", ".join(json.dumps(r) for r in v[:rows])
            out.append(f' "{k}": [{shown}, ... {len(v) - rows} more rows]{end}')
        elif isinstance(v, list) and len(v) > 2 * rows:
            shown = ", ".join(json.dumps(r) for r in v[:2 * rows])
            out.append(f' "{k}": [{shown}, ... {len(v) - 2 * rows} more]{end}')
        else:
            out.append(f' "{k}": {json.dumps(v)}{end}')
    out.append("}")
    return "\n".join(out)


def pose_error(t: list[list[float]], gt: np.ndarray) -> str:
    t = np.asarray(t)
    return f"{rotation_error_deg(t[:3, :3], gt[:3, :3]):.2f} deg / {np.linalg.norm(t[:3, 3] - gt[:3, 3]) * 100:.1f} cm"


def rigid(client: Any) -> None:
    d = REAL / "3dmatch_redkitchen"
    files = {"source": ("cloud_bin_1.ply", (d / "cloud_bin_1.ply").read_bytes()),
             "target": ("cloud_bin_0.ply", (d / "cloud_bin_0.ply").read_bytes())}
    r = client.post("/register", files=files)
    body = r.json()
    meta = json.loads((d / "pairs.json").read_text())
    gt = next(np.asarray(p["T_source_to_target"]) for p in meta["pairs"]
              if p["source"] == "cloud_bin_1.ply" and p["target"] == "cloud_bin_0.ply")
    print(f"## rigid (HTTP {r.status_code}; pose error {pose_error(body['transformation'], gt)})\n")
    print(layout(body))


def image_to_cloud(client: Any) -> None:
    d = REAL / "7scenes_redkitchen_2d3d"
    data = {"mode": "image_to_cloud", "intrinsics": json.dumps({"fx": 585, "fy": 585, "cx": 320, "cy": 240})}
    files = {"image": ("c.png", (d / "images" / "frame-000250.color.png").read_bytes()),
             "depth": ("d.png", (d / "depth" / "frame-000250.depth.png").read_bytes()),
             "cloud": ("f.ply", (d / "clouds" / "frag-000275-000295_voxel1cm.ply").read_bytes())}
    r = client.post("/register", data=data, files=files)
    body = r.json()
    gt = next(np.asarray(p["T_cloud_to_camera"]) for p in json.loads((d / "pairs.json").read_text())["pairs"]
              if p["image"].endswith("frame-000250.color.png"))
    print(f"\n## image_to_cloud (HTTP {r.status_code}; pose error {pose_error(body['transformation'], gt)})\n")
    print(layout(body))


def reasons(client: Any) -> None:
    from models.data.synthetic import make_scene_fragments
    a, b = make_scene_fragments(50_010)[0].points, make_scene_fragments(50_011)[1].points
    r = client.post("/register", files={"source": ("a.ply", _ply(a)), "target": ("b.ply", _ply(b))})
    body = r.json()
    print(f"\n## reasons (HTTP {r.status_code}; status {body['status']}, confidence {body['confidence']})\n")
    print("[" + ",\n ".join(json.dumps(x) for x in body["trust_reasons"]) + "]")


def nonrigid(client: Any) -> None:
    from bench.nonrigid import test_pairs
    p = test_pairs(0.45, 1.01, 1)[0]
    r = client.post("/register", files={"source": ("deform_src.ply", _ply(p.src)),
                                        "target": ("deform_ref.ply", _ply(p.ref))}, data={"mode": "nonrigid"})
    body = r.json()
    err = np.linalg.norm(p.src + np.asarray(body["flow"]) - p.src_warped, axis=1)
    print(f"\n## nonrigid (HTTP {r.status_code}; {p.kind}, overlap {p.overlap:.2f}, {len(p.src)} source points; "
          f"flow end-point error mean {err.mean() * 100:.1f} cm, median {np.median(err) * 100:.1f} cm)\n")
    print(layout(body))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("which", nargs="*", default=["rigid", "image_to_cloud", "reasons", "nonrigid"])
    args = ap.parse_args()
    with make_client(MODEL, I2C, args.threads, NONRIGID) as client:       # the lifespan loads the models
        for w in args.which:
            {"rigid": rigid, "image_to_cloud": image_to_cloud, "reasons": reasons, "nonrigid": nonrigid}[w](client)


if __name__ == "__main__":
    main()
