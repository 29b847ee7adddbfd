"""bench/i2c_photometric_probe.py: its settings are refinement keywords (the distinct-pose helper its multi-pose
probe uses, service.pipeline.photometric.distinct_poses, is tested in tests/service/test_photometric.py)."""
from __future__ import annotations

from bench.i2c_photometric_probe import SETTINGS
from service.pipeline.photometric import PHOTOMETRIC_DEFAULTS


def test_probe_settings_are_refinement_keywords():
    for kw in SETTINGS.values():
        assert set(kw) <= set(PHOTOMETRIC_DEFAULTS)
