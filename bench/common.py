"""What every benchmark script shares: the machine line of its meta, the optional matplotlib, the JSON + PNG."""
from __future__ import annotations

import json
import os
import platform
import sys
from pathlib import Path
from typing import Any, Callable


def machine() -> str:
    """E.g. 'x86_64, 2 cpus' (the ``meta.machine`` of every results file)."""
    return f"{platform.machine()}, {os.cpu_count()} cpus"


def load_average() -> list[float] | None:
    """1, 5, 15-minute load averages (None where the OS has none): recorded at a bench's end, because times
    measured while other work shared the cores are pessimistic."""
    return [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None


def run_meta(manifest: Any, **fields: Any) -> dict[str, Any]:
    """A results file's ``meta``: the model (a ModelManifest), the given fields, then machine, Python, load
    average at the end and the command line that made it (``python bench/<script> <args>``)."""
    return {"model": manifest.model_name, "version": manifest.version, **fields, "machine": machine(),
            "python": platform.python_version(), "load_average_at_end": load_average(),
            "command": f"python bench/{Path(sys.argv[0]).name} " + " ".join(sys.argv[1:])}


def add_pipeline_switches(ap: Any, one_shot: bool = True) -> None:
    """``--one-shot`` (when ``one_shot``) and ``--second-look`` on the argparse parser ``ap``: the rigid
    pipeline's switches with the choices of DIFFREG_ONE_SHOT / DIFFREG_SECOND_LOOK and the served defaults."""
    from service.settings import ONE_SHOT_SETTINGS, SECOND_LOOK_SETTINGS, served_switches
    served = served_switches()
    if one_shot:
        ap.add_argument("--one-shot", choices=ONE_SHOT_SETTINGS, default=served["one_shot"],
                        help=f"the one-shot hypothesis (DIFFREG_ONE_SHOT); default {served['one_shot']}, as served")
    ap.add_argument("--second-look", choices=SECOND_LOOK_SETTINGS, default=served["second_look"],
                    help=f"the second look for answers not ok (DIFFREG_SECOND_LOOK); default {served['second_look']}, "
                         "as served")


def pyplot() -> Any | None:
    """matplotlib.pyplot on the Agg backend, or None (with a note) when matplotlib is missing."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib missing: no plot")
        return None
    return plt


def summary_axes(results: dict[str, Any], figsize: tuple[float, float] = (8, 3.6)) -> tuple[Any, ...] | None:
    """For a plot of ``results["summary"]``: (figure, axes, summary, its names), or None without matplotlib."""
    plt = pyplot()
    if plt is None:
        return None
    fig, ax = plt.subplots(figsize=figsize)
    return fig, ax, results["summary"], list(results["summary"])


def recall_bars(ax: Any, results: dict[str, Any]) -> None:
    """On ``ax``: results["splits"][split][method]["recall"] as grouped bars (%), one group per split."""
    import numpy as np
    splits = list(results["splits"])
    methods = list(next(iter(results["splits"].values())))
    w = 0.8 / len(methods)
    for k, m in enumerate(methods):
        # a method a split did not measure (absent there) gets no bar, not a 0 % one
        vals = [results["splits"][s].get(m, {}).get("recall", float("nan")) * 100 for s in splits]
        ax.bar(np.arange(len(splits)) + k * w, vals, w, label=m)
    ax.set_xticks(np.arange(len(splits)) + w * (len(methods) - 1) / 2, [s.replace("_", "\n") for s in splits],
                  fontsize=8)
    ax.set_ylabel("registration recall (%)")
    ax.set_ylim(0, 105)


PACKAGES = ("numpy", "scipy", "onnxruntime", "opencv-python-headless", "open3d", "torch", "Pillow")


def package_versions() -> dict[str, str]:
    """The installed versions of the packages a result depends on (those installed): small numeric differences
    between installs move RANSAC and ICP answers, so every results file records them (``meta.packages``)."""
    from importlib import metadata

    got = {}
    for name in PACKAGES:
        try:
            got[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return got


def write_results(results: dict[str, Any], out: Path,
                  plot: Callable[[dict[str, Any], Path], None] | None = None) -> None:
    """``out`` (JSON) and, beside it, the plot (when given) as ``out`` with a .png suffix."""
    out.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(results.get("meta"), dict):
        results["meta"].setdefault("packages", package_versions())
    out.write_text(json.dumps(results, indent=1) + "\n")
    if plot is None:
        print(f"wrote {out}")
        return
    plot(results, out.with_suffix(".png"))
    print(f"wrote {out} and {out.with_suffix('.png')}")
