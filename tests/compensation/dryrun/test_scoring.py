"""The dry run's exact nearest-centre distances (``scoring.nearest_within``)."""

import numpy as np
from scipy.spatial import cKDTree

from ronaf.compensation.dryrun.scoring import centre_grid, nearest_within


def test_nearest_within_is_the_exact_nearest_distance():
    """Against a k-d tree's exact query: queries near the points (as the cut's surface points are
    near the plan's centres), far from them, outside the grid's box, bounded by the nearest point or
    by a far one; on a grid coarsened because the points span more cells than it keeps."""
    rng = np.random.default_rng(5)
    t = np.linspace(0.0, 8 * np.pi, 20000)
    pts = np.c_[4e-3 * np.cos(t) * t / t[-1], 4e-3 * np.sin(t) * t / t[-1], -1e-3 * (t > 12)]
    for points in (pts, np.vstack([pts, [[0.5, 0.5, 0.5]]])):  # the far point coarsens the grid
        grid = centre_grid(points)
        tree = cKDTree(points)
        rows = rng.integers(0, len(points), 3000)
        q = np.vstack([points[rows[:1000]] + rng.normal(0.0, 2e-3, (1000, 3)),
                       points[rows[1000:2000]] + rng.normal(0.0, 2e-5, (1000, 3)),
                       rng.uniform(-8e-3, 8e-3, (1000, 3))])
        want = tree.query(q)[0]
        np.testing.assert_allclose(nearest_within(grid, q, points[rows]), want, rtol=1e-12, atol=0)
        np.testing.assert_allclose(nearest_within(grid, q, points[tree.query(q)[1]]), want, rtol=1e-12, atol=0)
