"""The envelope test answers the same with or without the row hint (the hint only makes it faster)."""

import numpy as np

from compensation.safety import Envelope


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
