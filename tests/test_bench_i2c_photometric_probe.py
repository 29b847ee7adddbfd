"""bench/i2c_photometric_probe.py: the helper that picks the plan's distinct poses for the multi-pose probe."""
from __future__ import annotations

import numpy as np

from bench.i2c_photometric_probe import SETTINGS, _distinct
from service.pipeline.photometric import PHOTOMETRIC_DEFAULTS
from service.pipeline.pose import make_transform


def _turn(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def test_distinct_drops_near_copies_and_stops_at_n():
    base = np.eye(4)
    near = make_transform(_turn(3.0), np.array([0.05, 0, 0]))          # 3° and 5 cm: the same pose
    moved = make_transform(np.eye(3), np.array([0.5, 0, 0]))
    turned = make_transform(_turn(30.0), np.zeros(3))
    got = _distinct([base, near, moved, near, turned, moved], 5)
    assert len(got) == 3 and got[0] is base and got[1] is moved and got[2] is turned
    assert len(_distinct([base, moved, turned], 2)) == 2


def test_probe_settings_are_refinement_keywords():
    for kw in SETTINGS.values():
        assert set(kw) <= set(PHOTOMETRIC_DEFAULTS)
