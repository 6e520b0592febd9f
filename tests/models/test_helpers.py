"""Small helpers of the models: the angle of a rotation, the bounds of a point set."""

import numpy as np
import pytest

from ronaf.models.poses import log_so3, rot_x, rot_z, rotation_angle, rotvec_to_R


def test_rotation_angle_is_the_rotation_vector_s_length():
    rng = np.random.default_rng(3)
    for w in rng.normal(0.0, 1.0, (20, 3)):
        w *= rng.uniform(0.0, 3.1) / np.linalg.norm(w)
        R = rotvec_to_R(w)
        assert rotation_angle(R) == pytest.approx(np.linalg.norm(w), abs=1e-7)
        assert rotation_angle(R) == pytest.approx(np.linalg.norm(log_so3(R[None])[0]), abs=1e-7)
    assert rotation_angle(np.eye(3)) == 0.0
    assert rotation_angle(rot_z(np.pi)) == pytest.approx(np.pi)
    assert rotation_angle(rot_x(0.3) @ rot_x(-0.1)) == pytest.approx(0.2)


def test_bounds_are_numpy_s_min_and_max():
    from ronaf.models.milling import bounds

    P = np.random.default_rng(4).normal(size=(1000, 3))
    lo, hi = bounds(P)
    np.testing.assert_array_equal(lo, P.min(axis=0))
    np.testing.assert_array_equal(hi, P.max(axis=0))
