"""The EKF's closed-form epoch transition against GTSAM's CombinedImuFactor linearisation."""

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X

from lumenpose.fusion.imu import epoch_transition, factor_transition, preintegration_params
from lumenpose.sensors.imu import ImuSpec

#: an IMU noisy enough that every preintegration covariance entry clears GTSAM's 1e-9
#: "is it diagonal" test, so the factor's noise model is the full covariance
NOISY = ImuSpec(
    gyro_noise_rad_s_rthz=0.05,
    accel_noise_m_s2_rthz=0.5,
    gyro_bias_rw_rad_s2_rthz=0.01,
    accel_bias_rw_m_s3_rthz=0.1,
    gyro_bias_sigma_rad_s=0.01,
    accel_bias_sigma_m_s2=0.1,
)


def _pim(seed: int, rate_rad_s: float, n: int = 5, dt_s: float = 1e-3, spec=None):
    rng = np.random.default_rng(seed)
    bias = gtsam.imuBias.ConstantBias(rng.normal(0, 0.05, 3), rng.normal(0, 0.01, 3))
    params = preintegration_params(spec or ImuSpec.bmi088(), integration_sigma=1e-3)
    pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
    w = rng.normal(size=3)
    w *= rate_rad_s / np.linalg.norm(w)
    for _ in range(n):
        a = np.array([0.0, 0.0, 9.81]) + rng.normal(0, 3.0, 3)
        pim.integrateMeasurement(a, w + rng.normal(0, 0.2, 3), dt_s)
    R = gtsam.Rot3.Expmap(rng.normal(size=3))
    nav = gtsam.NavState(gtsam.Pose3(R, rng.normal(size=3)), rng.normal(size=3))
    return pim, nav, bias


@pytest.mark.parametrize("seed, rate", [(1, 0.1), (2, 3.5), (3, 8.0)])
def test_closed_form_transition_equals_the_factor_linearisation(seed, rate):
    pim, nav, bias = _pim(seed, rate)
    nav_j, Phi, Q = epoch_transition(pim, nav, bias)
    ref_j, Phi_ref, Q_ref = factor_transition(pim, nav, bias)
    assert nav_j.equals(ref_j, 1e-12)
    # navigation columns in closed form (exact), bias columns by forward differences of the
    # preintegration's own first-order correction
    assert np.abs(Phi[:, :9] - Phi_ref[:, :9]).max() < 1e-12
    assert np.abs(Phi[:, 9:] - Phi_ref[:, 9:]).max() < 1e-8 * np.abs(Phi_ref[:, 9:]).max()
    assert np.allclose(Q, Q.T, atol=0) and np.all(np.linalg.eigvalsh(Q) > 0)


@pytest.mark.parametrize("seed", [6, 7])
def test_process_noise_equals_the_factors_when_gtsam_keeps_the_full_covariance(seed):
    """Frames, order and signs of Q: with a noisy IMU over 0.1 s the factor's noise model is
    the full preintegration covariance, and Q must equal ``A_j^-1 A_j^-T`` entry by entry."""
    pim, nav, bias = _pim(seed, 2.0, n=10, dt_s=0.01, spec=NOISY)
    f = gtsam.CombinedImuFactor(X(0), V(0), X(1), V(1), B(0), B(1), pim)
    assert not isinstance(f.noiseModel(), gtsam.noiseModel.Diagonal)
    _, Phi, Q = epoch_transition(pim, nav, bias)
    _, Phi_ref, Q_ref = factor_transition(pim, nav, bias)
    scale = np.sqrt(np.outer(np.diag(Q_ref), np.diag(Q_ref)))
    assert np.abs(Q - Q_ref).max() / scale.max() < 1e-9
    assert np.abs((Q - Q_ref) / scale).max() < 1e-6
    assert np.abs(Phi - Phi_ref).max() < 1e-7 * np.abs(Phi_ref).max()


def test_gtsam_factor_noise_collapses_to_its_diagonal_at_short_epochs():
    """GTSAM's ``Gaussian::Covariance(smart=true)`` calls a covariance diagonal when every
    off-diagonal entry is below 1e-9 (absolute). A 5 ms preintegration's p-v covariance is
    ~1e-11, so the built-in factor drops it; the EKF keeps it. Pinned so a GTSAM change shows."""
    pim, _, _ = _pim(4, 2.0)
    C = np.array(pim.residualCovariance())  # the factor's noise before the test
    pv = C[3:6, 6:9]
    assert 1e-13 < np.abs(pv).max() < 1e-9  # a real correlation, under the absolute threshold
    f = gtsam.CombinedImuFactor(X(0), V(0), X(1), V(1), B(0), B(1), pim)
    assert isinstance(f.noiseModel(), gtsam.noiseModel.Diagonal)


def test_the_smoothers_imu_factor_keeps_the_full_covariance_at_short_epochs():
    """Where GTSAM's own factor turns Diagonal (above), the smoothers' factor carries the
    PIM's full residual covariance, and its error is the built-in factor's."""
    from lumenpose.fusion.config import FusionConfig
    from lumenpose.fusion.factors import Factors
    from lumenpose.sensors.scenario import preset, simulate

    pim, nav, bias = _pim(4, 2.0)
    cfg = FusionConfig.from_scenario(simulate(preset("hover", "ccd", 0.3), 0))
    f = Factors(cfg, False).imu(1, pim)
    assert not isinstance(f.noiseModel(), gtsam.noiseModel.Diagonal)
    C = np.array(pim.residualCovariance())
    assert np.abs(f.noiseModel().covariance() - C).max() < 1e-12 * np.abs(C).max()
    built_in = gtsam.CombinedImuFactor(X(0), V(0), X(1), V(1), B(0), B(1), pim)
    vals = gtsam.Values()
    nav_j = pim.predict(nav, bias)
    off = gtsam.Pose3(gtsam.Rot3.Expmap(np.array([1e-4, 0, 0])), np.array([1e-5, 0, 0]))
    for key, v in ((X(0), nav.pose()), (X(1), nav_j.pose().compose(off))):
        vals.insert(key, v)
    vals.insert(V(0), nav.velocity())
    vals.insert(V(1), nav_j.velocity())
    vals.insert(B(0), bias)
    vals.insert(B(1), bias)
    assert np.allclose(f.unwhitenedError(vals), built_in.unwhitenedError(vals), rtol=0, atol=1e-15)
    e, e0 = f.error(vals), built_in.error(vals)
    assert 1e-7 < abs(e - e0) / e0 < 1e-3  # the same residual, weighted with the correlations


def test_transition_propagates_like_monte_carlo_of_the_preintegration():
    """The error-state Phi maps initial errors to the predicted state: a perturbed start
    predicted through the same PIM lands where Phi says (first order)."""
    pim, nav, bias = _pim(5, 2.0)
    nav_j, Phi, _ = epoch_transition(pim, nav, bias)
    rng = np.random.default_rng(0)
    for _ in range(5):
        dx = rng.normal(size=15) * np.r_[[1e-4] * 3, [1e-4] * 3, [1e-4] * 3, [1e-3] * 3, [1e-4] * 3]
        pose = nav.pose().retract(dx[0:6])
        start = gtsam.NavState(pose, nav.velocity() + dx[6:9])
        b = bias.retract(dx[9:15])
        end = pim.predict(start, b)
        d = nav_j.localCoordinates(end)
        got = np.r_[d[0:6], nav_j.attitude().matrix() @ d[6:9]]
        want = (Phi @ dx)[0:9]
        assert np.allclose(got, want, rtol=0, atol=1e-3 * np.abs(want).max())


def test_the_smoothers_imu_factor_carries_the_lag_noise_the_ekf_adds():
    """A filtered IMU's lag (:func:`~lumenpose.fusion.imu.lag_covariance`): the factor's
    covariance is the PIM's plus exactly the ``Q`` term the EKF adds."""
    from lumenpose.fusion.config import FusionConfig
    from lumenpose.fusion.factors import Factors
    from lumenpose.fusion.imu import lag_covariance
    from lumenpose.sensors.scenario import preset, simulate

    pim, _, _ = _pim(4, 2.0)
    cfg = FusionConfig.from_scenario(simulate(preset("hover", "ccd", 0.3), 0))
    lag = (1e-6, 4e-5)
    f = Factors(cfg, False).imu(1, pim, 0.0, lag)
    extra = f.noiseModel().covariance() - np.array(pim.residualCovariance())
    Q = lag_covariance(lag, pim.deltaTij())
    assert np.abs(extra - Q).max() < 1e-12 * np.abs(Q).max() and Q[6, 6] == 4e-5
