"""bench/i2c_choice_probe.py: its variants override the route's pose settings only, and it refuses unknown names."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from bench.i2c_choice_probe import VARIANTS
from service.pipeline.image_to_cloud import PNP_DEFAULTS

ROOT = Path(__file__).resolve().parents[1]


def test_variants_are_pose_settings_and_include_the_served_and_the_old_route():
    for kw in VARIANTS.values():
        assert set(kw) <= set(PNP_DEFAULTS)
    assert VARIANTS["served"] == {} and VARIANTS["before_choice"]["photometric_candidates"] == 0


def test_an_unknown_variant_is_refused_before_any_work():
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "i2c_choice_probe.py"), "--variants", "served,nope"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "unknown variants ['nope']" in r.stderr
