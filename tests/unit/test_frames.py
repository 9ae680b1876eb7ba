import numpy as np
import pytest

from lumenpose.sensors.errors import InputError
from lumenpose.sensors.frames import (
    matrix_to_paper_euler,
    paper_euler_to_matrix,
    rotation_angle,
    so3_exp,
    so3_log,
)
from lumenpose.sensors.paper_tables import CCD_POSES_SET


def paper_rx(a):  # seed 000 Eq. 4, verbatim
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, s], [0, -s, c]])


def paper_ry(b):  # Eq. 5
    c, s = np.cos(b), np.sin(b)
    return np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])


def paper_rz(g):  # Eq. 6
    c, s = np.cos(g), np.sin(g)
    return np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])


def test_paper_euler_matrix_equals_the_papers_eq7_product():
    rng = np.random.default_rng(0)
    for a, b, g in rng.uniform(-1.5, 1.5, (50, 3)):
        R = paper_euler_to_matrix(a, b, g)
        assert np.allclose(R, paper_ry(b) @ paper_rx(a) @ paper_rz(g), atol=1e-15)
        # Eq. 7 element (2,3) = sin(alpha), (2,2) = cos a cos g (1-based)
        assert R[1, 2] == pytest.approx(np.sin(a), abs=1e-15)
        assert R[1, 1] == pytest.approx(np.cos(a) * np.cos(g), abs=1e-15)


def test_paper_euler_round_trip_is_exact_including_the_papers_poses():
    rng = np.random.default_rng(1)
    angles = list(rng.uniform([-1.5, -3.1, -3.1], [1.5, 3.1, 3.1], (200, 3)))
    angles += [np.deg2rad(p[1:]) for p in CCD_POSES_SET]
    for ang in angles:
        back = matrix_to_paper_euler(paper_euler_to_matrix(*ang))
        assert np.allclose(back, ang, atol=1e-12)


def test_paper_euler_gimbal_lock_still_reproduces_the_matrix():
    for alpha in (np.pi / 2, -np.pi / 2):
        R = paper_euler_to_matrix(alpha, 0.3, -0.2)
        a, b, g = matrix_to_paper_euler(R)
        assert g == 0.0
        assert np.allclose(paper_euler_to_matrix(a, b, g), R, atol=1e-9)


def test_non_rotation_and_nan_are_refused():
    with pytest.raises(InputError, match="not a rotation"):
        matrix_to_paper_euler(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(InputError, match="3x3"):
        matrix_to_paper_euler(np.eye(2))
    with pytest.raises(InputError, match="alpha"):
        paper_euler_to_matrix(float("nan"), 0, 0)


def test_so3_exp_log_round_trip_near_zero_and_near_pi():
    rng = np.random.default_rng(2)
    for w in [
        np.zeros(3),
        np.array([1e-9, 0, 0]),
        *rng.normal(0, 1, (20, 3)),
        np.array([0, 0, np.pi - 1e-6]),
        np.array([np.pi - 1e-8, 0, 0]) / 1.0,
    ]:
        R = so3_exp(w)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.allclose(so3_exp(so3_log(R)), R, atol=1e-9)
    assert rotation_angle(np.eye(3), so3_exp([0, 0, 0.3])) == pytest.approx(0.3)


def test_so3_log_recovers_the_rotation_vector_near_pi_on_any_axis():
    """Within 1e-4 rad of pi, off the coordinate axes: the old log (the symmetric part
    0.5 (R + I) unsymmetrised) was off by ~1.4 (pi - theta), up to 1.4e-4 rad."""
    import gtsam

    rng = np.random.default_rng(3)
    for gap in (1e-3, 1e-4, 1e-6, 1e-9):
        for _ in range(20):
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            w = (np.pi - gap) * axis
            R = so3_exp(w)
            assert np.abs(so3_log(R) - w).max() < 1e-8
            assert np.abs(so3_log(R) - gtsam.Rot3.Logmap(gtsam.Rot3(R))).max() < 1e-8
