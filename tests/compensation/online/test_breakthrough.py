"""The breakthrough detector, the region it excludes and the local map, on their own."""

import math

import numpy as np
import pytest

from ronaf.compensation.online.breakthrough import BreakthroughConfig, Detector, ramped, region_lift
from ronaf.compensation.online.localmap import LocalMap
from ronaf.compensation.online.tables import breakthrough_config
from ronaf.models.errors import RonafValueError

DT = 0.004


def _feed(det: Detector, ratios, f_pred: float = 10.0) -> list[int]:
    """The periods (indices) at which the detector fires on the measured/predicted ratios given."""
    return [k for k, x in enumerate(ratios) if det.step(x * f_pred, f_pred, True)]


def test_a_drop_to_soft_tissue_fires_within_a_few_periods_and_the_scatter_never():
    """In a steady cut at index 1.1 (+-15 % scatter, a slow 30 % swell), nothing; the index falling
    to 0.1 (soft tissue) fires within 3 periods (threshold / (drop - drift))."""
    rng = np.random.default_rng(0)
    cfg = BreakthroughConfig(enabled=True)
    det = Detector(cfg, DT)
    steady = 1.1 * (1 + 0.15 * np.clip(rng.standard_normal(5000), -1, 1)) * (1 + 0.3 * np.sin(np.arange(5000) * DT))
    assert _feed(det, steady) == []
    fired = _feed(det, [0.1] * 20)
    assert fired and fired[0] <= math.ceil(cfg.threshold / (0.9 - cfg.drift)) + 1, fired
    # a cut that begins in soft tissue (no bone to drop from) fires on the soft floor once settled
    det = Detector(cfg, DT)
    fired = _feed(det, [0.2] * 100)
    assert fired and fired[0] * DT <= cfg.settle_s + (cfg.soft_cycles + 1) * DT, fired
    # not while the prediction is below min_force (air moves, a light touch), nor while not cutting
    det = Detector(cfg, DT)
    assert _feed(det, [0.0] * 200, f_pred=0.5 * cfg.min_force) == []
    assert not any(det.step(0.0, 10.0, False) for _ in range(200))


def test_the_region_is_lifted_over_with_the_ball_s_footprint_and_at_the_lift_speed():
    """A pass at the floor through an excluded region: the ball's lowest point over the region stays
    clearance above where the breach was, the lift starts and ends at the lift speed, and a pass
    a ball radius beyond the region's edge is left alone."""
    cfg = BreakthroughConfig(exclude_radius=1e-3, clearance=0.3e-3, lift_speed=2e-3)
    r, floor = 2.25e-3, -1.0e-3
    x = np.linspace(-8e-3, 8e-3, 1601)  # 10 um apart
    p = np.column_stack([x, np.zeros_like(x), np.full_like(x, floor + r)])
    lift = region_lift(p, np.array([0.0, 0.0]), -0.9e-3, r, cfg)
    assert lift[800] == pytest.approx(-0.9e-3 + 0.3e-3 - floor)  # over the centre: bottom at breach + clearance
    assert lift[0] == 0.0 and lift[-1] == 0.0
    far = region_lift(p + [0.0, r + cfg.exclude_radius + 1e-4, 0.0], np.zeros(2), -0.9e-3, r, cfg)
    assert not far.any()
    step = 2e-3 * DT
    smooth = ramped(lift, step)
    assert (smooth >= lift - 1e-15).all() and np.abs(np.diff(smooth)).max() <= step + 1e-15


def test_the_map_keeps_the_cut_its_force_and_index_and_hands_out_what_changed():
    m = LocalMap.over(np.array([[0.0, 0.0, 0.0], [2e-3, 0.0, 0.0]]), 2.25e-3)
    assert m.enter(np.array([0.0, 0.0, 2.25e-3 + 0.1e-3]), 2.25e-3, 5.0, 1.0) == 0  # above the bone: nothing
    n = m.enter(np.array([0.0, 0.0, 2.25e-3 - 0.5e-3]), 2.25e-3, 12.0, 0.9)
    assert n > 0 and m.surface.h.min() == pytest.approx(-0.5e-3, abs=5e-6)  # the cell nearest the centre
    pts = m.take_changes()
    assert pts.shape == (n, 6) and np.allclose(pts[:, 3], 12.0) and np.allclose(pts[:, 4], 0.9) and not pts[:, 5].any()
    assert len(m.take_changes()) == 0
    m.mark(np.array([0.0, 0.0, 0.0]), -0.5e-3, 1e-3)
    cells = m.take_changes()
    assert cells[:, 5].all() and np.pi * 10**2 * 0.9 < len(cells) < np.pi * 11**2  # the 1 mm disc in 0.1 mm cells
    assert m.arrays()["breaches"].shape == (1, 4)


def test_the_map_along_a_path_is_the_ball_cut_and_counts_what_it_lowered():
    """Entered along a dense path (where the blocks of its tile grid a ball cannot reach are
    skipped), the map's surface is the plain ball cut's (to rounding), every lowered cell carries its force, and
    the count is the cells whose height changed; skipping the shadow of the ball before changes
    nothing (the same map with the last ball forgotten before each entry)."""
    from ronaf.models.footprint import ball_cut, tile_max

    r = 2.25e-3
    t = np.linspace(0.0, 3 * np.pi, 900)
    path = np.c_[(1e-3 + 2e-3 * t / t[-1]) * np.cos(t), (1e-3 + 2e-3 * t / t[-1]) * np.sin(t), r - 0.6e-3 - 0.3e-3 * (t > 5)]
    m = LocalMap.over(path, r)
    ref = m.surface.copy()
    forgetful = LocalMap.over(path, r)
    for k, p in enumerate(path):
        before = m.surface.h.copy()
        n = m.enter(p, r, float(k), 1.0)
        forgetful.last[:] = 0.0
        assert forgetful.enter(p, r, float(k), 1.0) == n
        ball_cut(ref.h, ref.x0, ref.y0, ref.res, *p, r, True)
        np.testing.assert_allclose(m.surface.h, ref.h, rtol=0, atol=1e-15)  # m: the same cut to rounding
        lowered = m.surface.h < before
        assert n == lowered.sum() and (m.force[lowered] == k).all()
    np.testing.assert_array_equal(m.tiles, tile_max(m.surface.h))
    for a, b in ((m.surface.h, forgetful.surface.h), (m.force, forgetful.force), (m.changed, forgetful.changed)):
        np.testing.assert_array_equal(a, b)


def test_the_config_table_names_a_bad_key_or_value():
    assert breakthrough_config({"exclude_radius_mm": 3.0}).exclude_radius == pytest.approx(3e-3)
    with pytest.raises(RonafValueError, match="unknown key"):
        breakthrough_config({"radius": 1.0})
    with pytest.raises(RonafValueError, match="threshold"):
        breakthrough_config({"threshold": -1.0})
