"""The envelope: the same answer with or without the row hint (the hint only makes it faster), and a point pulled back to its
margin."""

import numpy as np

from ronaf.compensation.online.envelope import Envelope


def test_envelope_hint_gives_the_same_answer():
    rng = np.random.default_rng(4)
    s = np.linspace(0, 4 * np.pi, 4000)
    path = np.column_stack([4e-3 * np.cos(s), 4e-3 * np.sin(s), -0.5e-3 * s / np.pi])  # a helix, rows 6 um apart
    env = Envelope(path, 0.5e-3, window=64)
    for _ in range(2000):
        k = int(rng.integers(len(path)))
        p = path[int(rng.integers(len(path)))] + rng.normal(scale=0.4e-3, size=3)
        exact = float(np.linalg.norm(path - p, axis=1).min()) <= 0.5e-3
        assert env.inside(p, near=k) == exact == env.inside(p)


def test_pull_within_moves_a_point_to_the_margin_of_its_nearest_centre():
    """Envelope.pull_within: a point farther than the margin from every planned centre comes back
    along the line to the nearest one, to exactly the margin; a point within it stays (None). The
    nearest centre counts even far from the row it is asked near (the tree decides)."""
    P = np.stack([np.linspace(0, 10e-3, 1001), np.zeros(1001), np.zeros(1001)], axis=1)  # a line along x, 10 um apart
    env = Envelope(P, 0.5e-3)
    assert env.pull_within(np.array([2e-3, 0.04e-3, 0.0]), 0.05e-3, near=200) is None
    p = np.array([2e-3, 0.3e-3, -0.4e-3])  # 0.5 mm off the line, near row 200
    q = env.pull_within(p, 0.05e-3, near=200)
    np.testing.assert_allclose(q, [2e-3, 0.03e-3, -0.04e-3], atol=1e-12)
    q = env.pull_within(p, 0.05e-3, near=900)  # asked far from it: the tree finds row 200
    np.testing.assert_allclose(q, [2e-3, 0.03e-3, -0.04e-3], atol=1e-12)
