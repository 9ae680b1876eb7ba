"""The EKF's compiled IMU propagation (``lumenpose.fusion.propagation``) against its oracles:
GTSAM's ``PreintegratedCombinedMeasurements`` (mean, bias Jacobians, covariance), the
transition from GTSAM's own prediction Jacobians (``lumenpose.fusion.imu.epoch_transition``),
filterpy's covariance prediction, ``Pose3.retract`` and numerical derivatives."""

import gtsam
import numpy as np
import pytest
from filterpy import kalman

from lumenpose.fusion import propagation as pg
from lumenpose.fusion.imu import (
    epoch_transition,
    gap_covariance,
    noise_densities,
    preintegration_params,
)
from lumenpose.fusion.numerical import numerical_jacobian
from lumenpose.sensors.imu import GRAVITY_M_S2, ImuSpec

G = np.array([0.0, 0.0, -GRAVITY_M_S2])
NOISY = ImuSpec(0.05, 0.5, 0.01, 0.1, 0.01, 0.1)


def _both(seed: int, rate_rad_s: float, n: int, dt_s: float, spec: ImuSpec):
    """The same random samples into GTSAM's PIM and the compiled buffer."""
    rng = np.random.default_rng(seed)
    bias = gtsam.imuBias.ConstantBias(rng.normal(0, 0.05, 3), rng.normal(0, 0.01, 3))
    pim = gtsam.PreintegratedCombinedMeasurements(preintegration_params(spec, 1e-3), bias)
    buf = pg.new_buffer(bias.vector())
    noise = noise_densities(spec, 1e-3)
    w = rng.normal(size=3)
    w *= rate_rad_s / np.linalg.norm(w)
    for _ in range(n):
        a = np.array([0.0, 0.0, 9.81]) + rng.normal(0, 3.0, 3)
        wk = w + rng.normal(0, 0.2, 3)
        pim.integrateMeasurement(a, wk, dt_s)
        pg.integrate(buf, a, wk, dt_s, noise)
    R = gtsam.Rot3.Expmap(rng.normal(size=3))
    nav = gtsam.NavState(gtsam.Pose3(R, rng.normal(size=3)), rng.normal(size=3))
    return pim, buf, nav, bias


CASES = [(1, 0.1, 5, 1e-3), (2, 3.5, 10, 2e-3), (3, 8.0, 20, 5e-3), (4, 0.0, 3, 1e-3)]


@pytest.mark.parametrize("spec", [ImuSpec.bmi088(), NOISY], ids=["bmi088", "noisy"])
@pytest.mark.parametrize("seed, rate, n, dt", CASES)
def test_the_compiled_preintegration_is_gtsams(seed, rate, n, dt, spec):
    pim, buf, _, _ = _both(seed, rate, n, dt, spec)
    assert buf[pg.DT] == pytest.approx(pim.deltaTij(), rel=1e-15)
    R = pg.so3_functions(buf[pg.ZETA : pg.ZETA + 3].copy())[0]
    assert np.abs(R - pim.deltaRij().matrix()).max() < 1e-15
    assert np.abs(buf[pg.ZETA + 3 : pg.ZETA + 6] - pim.deltaPij()).max() < 1e-15
    assert np.abs(buf[pg.ZETA + 6 : pg.ZETA + 9] - pim.deltaVij()).max() < 1e-14
    C = np.array(pim.preintMeasCov())
    S = buf[pg.COV : pg.COV + 225].reshape(15, 15)
    assert np.abs(S - C).max() < 1e-12 * np.abs(C).max()


@pytest.mark.parametrize("seed, rate, n, dt", CASES)
def test_the_transition_is_the_one_from_gtsams_prediction_jacobians(seed, rate, n, dt):
    pim, buf, nav, bias = _both(seed, rate, n, dt, NOISY)
    nav_j, Phi_ref, Q_ref = epoch_transition(pim, nav, bias)
    R, p, v = nav.attitude().matrix(), nav.position(), nav.velocity()
    R_j, p_j, v_j, Phi, Q = pg.transition(buf, R, p, v, G)
    assert np.abs(R_j - nav_j.attitude().matrix()).max() < 1e-14
    assert np.abs(p_j - nav_j.position()).max() < 1e-13
    assert np.abs(v_j - nav_j.velocity()).max() < 1e-13
    assert np.abs(Phi - Phi_ref).max() < 1e-12 * np.abs(Phi_ref).max()
    assert np.abs(Q - Q_ref).max() < 1e-12 * np.abs(Q_ref).max()


def test_the_covariance_step_is_filterpys_predict_and_carries_the_extra_states():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(21, 21))
    P = A @ A.T
    Phi = np.eye(15) + 0.1 * rng.normal(size=(15, 15))
    B = rng.normal(size=(15, 15))
    Q = B @ B.T
    out = pg.propagate_covariance(P, Phi, Q)
    _, want = kalman.predict(np.zeros(15), P[:15, :15], Phi, Q)
    assert np.abs(out[:15, :15] - want).max() < 1e-12 * np.abs(want).max()
    assert np.array_equal(out[15:, 15:], P[15:, 15:])
    assert np.allclose(out[:15, 15:], Phi @ P[:15, 15:], rtol=1e-14, atol=0)
    assert np.array_equal(out, out.T)


def test_retract_is_pose3s_with_velocity_and_bias_added():
    rng = np.random.default_rng(1)
    R = gtsam.Rot3.Expmap(rng.normal(size=3))
    p, v, b = rng.normal(size=3), rng.normal(size=3), rng.normal(size=6)
    for scale in (1e-9, 1e-3, 0.5):
        dx = rng.normal(size=15) * scale
        R2, p2, v2, b2 = pg.retract(R.matrix(), p, v, b, dx)
        want = gtsam.Pose3(R, p).retract(dx[0:6])
        assert np.abs(R2 - want.rotation().matrix()).max() < 1e-15
        assert np.abs(p2 - want.translation()).max() < 1e-14
        assert np.array_equal(v2, v + dx[6:9]) and np.array_equal(b2, b + dx[9:15])


@pytest.mark.parametrize("theta", [[0.0, 0.0, 0.0], [1e-3, -2e-3, 5e-4], [0.3, -0.2, 0.9]])
def test_the_right_jacobians_derivative_is_the_numerical_one(theta):
    theta = np.array(theta)
    v = np.array([0.3, -1.2, 0.7])

    def jr_v(t):
        return pg.so3_functions(t)[1] @ v

    got = pg.d_jr_times(theta, v)
    want = numerical_jacobian(jr_v, theta, 1e-6)
    assert np.abs(got - want).max() < 1e-8


def test_the_state_now_is_the_transition_at_the_newest_sample():
    """One instant: the pose and its covariance both moved over the preintegration."""
    pim, buf, nav, bias = _both(5, 2.0, 10, 1e-3, NOISY)
    rng = np.random.default_rng(2)
    A = rng.normal(size=(15, 15))
    P = A @ A.T * 1e-6
    nav_j, Phi, Q = epoch_transition(pim, nav, bias)
    R, p, v = nav.attitude().matrix(), nav.position(), nav.velocity()
    no_gap = (0.0, np.array([0.3, 2.0]))
    s = pg.state_at_end(buf, R, p, v, G, P, *no_gap)
    P9 = (Phi @ P @ Phi.T + Q)[:9, :9]
    assert np.abs(s[0:9].reshape(3, 3) - nav_j.attitude().matrix()).max() < 1e-14
    assert np.abs(s[9:12] - nav_j.position()).max() < 1e-13
    assert np.abs(s[15:].reshape(9, 9) - P9).max() < 1e-12 * np.abs(P9).max()
    empty = pg.new_buffer(bias.vector())
    s0 = pg.state_at_end(empty, R, p, v, G, P, *no_gap)
    assert np.array_equal(s0[9:12], nav.position()) and np.array_equal(
        s0[15:].reshape(9, 9), P[:9, :9]
    )
    # with an IMU gap in it: the gap model's noise on top, as the next epoch will add it
    sg = pg.state_at_end(buf, R, p, v, G, P, 0.8, no_gap[1])
    want = P9 + gap_covariance(0.8, 0.3, 2.0)[:9, :9]
    assert np.abs(sg[15:].reshape(9, 9) - want).max() < 1e-12 * np.abs(want).max()


def test_a_segment_of_no_length_changes_nothing():
    """An epoch at a sample's own time, then the sample: the segment between is empty (a
    division by its length would fail the filter)."""
    _, buf, _, _ = _both(1, 2.0, 3, 1e-3, NOISY)
    before = buf.copy()
    pg.integrate(buf, np.array([0.0, 0.0, 9.81]), np.ones(3), 0.0, np.ones(5))
    assert np.array_equal(buf, before)
