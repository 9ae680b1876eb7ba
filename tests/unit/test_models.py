import gtsam
import numpy as np
import pytest

from lumenpose.fusion.models import ccd_reading, psd_impact
from lumenpose.fusion.models.chain import point_in_sensor
from lumenpose.fusion.numerical import numerical_jacobian, numerical_pose_jacobian
from lumenpose.sensors.frames import so3_exp
from lumenpose.sensors.lccd import LinearCcdSensor
from lumenpose.sensors.psd import PsdCamera

CCD = LinearCcdSensor.paper()
CAM = PsdCamera(cx_m=1e-4, cy_m=-5e-5)
RNG = np.random.default_rng(11)
R = so3_exp([0.1, -0.15, 0.8])
T = np.array([2.4, 2.6, 1.0])
R_BS = so3_exp([0.02, -0.01, 0.3])
T_BS = np.array([0.03, -0.02, 0.05])
X = np.array([2.9, 2.2, 3.0])


def test_chain_jacobians_match_numerical():
    c = point_in_sensor(R, T, R_BS, T_BS, X)
    Jn = numerical_pose_jacobian(lambda Ri, ti: point_in_sensor(Ri, ti, R_BS, T_BS, X).p_s, R, T)
    assert np.allclose(c.J_pose, Jn, atol=1e-8)
    Jn = numerical_pose_jacobian(lambda Ri, ti: point_in_sensor(R, T, Ri, ti, X).p_s, R_BS, T_BS)
    assert np.allclose(c.J_extrinsic, Jn, atol=1e-8)
    Jn = numerical_jacobian(lambda x: point_in_sensor(R, T, R_BS, T_BS, x).p_s, X)
    assert np.allclose(c.J_anchor, Jn, atol=1e-8)


@pytest.mark.parametrize("u", range(4))
def test_ccd_reading_jacobians_match_numerical(u):
    unit = CCD.units[u]
    pr = ccd_reading.predict(unit, R, T, R_BS, T_BS, X)
    f = lambda Ri, ti: np.array([ccd_reading.predict(unit, Ri, ti, R_BS, T_BS, X).z_m])  # noqa
    assert np.allclose(pr.H_pose, numerical_pose_jacobian(f, R, T)[0], rtol=1e-6, atol=1e-10)
    g = lambda Ri, ti: np.array([ccd_reading.predict(unit, R, T, Ri, ti, X).z_m])  # noqa
    assert np.allclose(
        pr.H_extrinsic, numerical_pose_jacobian(g, R_BS, T_BS)[0], rtol=1e-6, atol=1e-10
    )
    h = lambda x: np.array([ccd_reading.predict(unit, R, T, R_BS, T_BS, x).z_m])  # noqa
    assert np.allclose(pr.H_anchor, numerical_jacobian(h, X)[0], rtol=1e-6, atol=1e-10)
    stack = ccd_reading.UnitStack.of(CCD.units)  # the filter's path, all units at once
    z, H, Ha, front = ccd_reading.predict_stack(stack, np.array([u]), R, T, R_BS, T_BS, X)
    assert z[0] == pytest.approx(pr.z_m, rel=1e-14) and front[0] == pr.in_front
    assert np.allclose(H[0], pr.H_pose, rtol=1e-12, atol=1e-15)
    assert np.allclose(Ha[0], pr.H_anchor, rtol=1e-12, atol=1e-15)


def test_psd_impact_jacobians_match_numerical():
    pr = psd_impact.predict(CAM, R, T, R_BS, T_BS, X)
    f = lambda Ri, ti: psd_impact.predict(CAM, Ri, ti, R_BS, T_BS, X).z_m  # noqa
    assert np.allclose(pr.H_pose, numerical_pose_jacobian(f, R, T), rtol=1e-6, atol=1e-11)
    g = lambda Ri, ti: psd_impact.predict(CAM, R, T, Ri, ti, X).z_m  # noqa
    assert np.allclose(
        pr.H_extrinsic, numerical_pose_jacobian(g, R_BS, T_BS), rtol=1e-6, atol=1e-11
    )
    h = lambda x: psd_impact.predict(CAM, R, T, R_BS, T_BS, x).z_m  # noqa
    assert np.allclose(pr.H_anchor, numerical_jacobian(h, X), rtol=1e-6, atol=1e-11)


def test_psd_predict_stack_is_predict_for_every_emitter():
    """The filter's path (all emitters of an observation at once) against the model."""
    Xs = np.array([X, X + [0.4, -0.3, 0.1], X + [-0.5, 0.2, -0.2], [2.4, 2.6, 0.5]])
    z, H, Ha, front = psd_impact.predict_stack(CAM, R, T, R_BS, T_BS, Xs)
    assert z.shape == (8,) and H.shape == (8, 6) and Ha.shape == (8, 3)
    for j, Xj in enumerate(Xs):
        pr = psd_impact.predict(CAM, R, T, R_BS, T_BS, Xj)
        sl = slice(2 * j, 2 * j + 2)
        assert front[j] == pr.in_front
        assert np.allclose(z[sl], pr.z_m, rtol=1e-13, atol=1e-16)
        assert np.allclose(H[sl], pr.H_pose, rtol=1e-12, atol=1e-15)
        assert np.allclose(Ha[sl], pr.H_anchor, rtol=1e-12, atol=1e-15)
    assert front.tolist() == [True, True, True, False]  # the last one is below the sensor


def test_ccd_predict_stack_flags_a_point_behind_the_lens():
    stack = ccd_reading.UnitStack.of(CCD.units)
    below = T + R @ (R_BS @ np.array([0.0, 0.0, -0.5]) + T_BS)  # under the sensor plane
    _, _, _, front = ccd_reading.predict_stack(stack, np.arange(4), R, T, R_BS, T_BS, below)
    assert not front.any()
    _, _, _, front = ccd_reading.predict_stack(stack, np.arange(4), R, T, R_BS, T_BS, X)
    assert front.all()


def _values():
    v = gtsam.Values()
    v.insert(0, gtsam.Pose3(gtsam.Rot3(R), T))
    v.insert(1, X)
    return v


@pytest.mark.parametrize("u", range(4))
def test_builtin_ccd_factor_is_exactly_the_reading_model(u):
    unit = CCD.units[u]
    pr = ccd_reading.predict(unit, R, T, R_BS, T_BS, X)
    z = pr.z_m + 3e-6
    bPs = gtsam.Pose3(gtsam.Rot3(R_BS), T_BS)
    fb = ccd_reading.builtin_factor(unit, z, 1e-6, 0, 1, bPs)
    fc = ccd_reading.custom_factor(unit, z, 1e-6, 0, 1, R_BS, T_BS)
    v = _values()
    # same whitened error 0.5 * (3 um / 1 um)^2 = 4.5 (+ the unweighted coordinate's ~1e-8)
    assert fb.error(v) == pytest.approx(4.5, rel=1e-6)
    assert fc.error(v) == pytest.approx(4.5, rel=1e-6)
    # same linearisation: the built-in's first row equals the custom factor's row
    Ab, _ = fb.linearize(v).jacobian()
    Ac, _ = fc.linearize(v).jacobian()
    assert np.allclose(Ab[0], Ac[0], rtol=1e-7, atol=1e-3)
    # the second image coordinate carries (almost) no weight: ~1e-9 of the reading's
    assert np.abs(Ab[1]).max() < 1e-8 * np.abs(Ab[0]).max()


def test_builtin_psd_factor_is_exactly_the_impact_model():
    cam = PsdCamera(cx_m=1e-4, cy_m=-5e-5)
    pr = psd_impact.predict(cam, R, T, R_BS, T_BS, X)
    bPs = gtsam.Pose3(gtsam.Rot3(R_BS), T_BS)
    cov = np.diag([4e-12, 9e-12])
    f = psd_impact.builtin_factor(cam, pr.z_m + np.array([2e-6, -3e-6]), cov, 0, 1, bPs)
    assert f.error(_values()) == pytest.approx(0.5 * (1.0 + 1.0), rel=1e-6)
    A, _ = f.linearize(_values()).jacobian()
    Lw = np.linalg.cholesky(np.linalg.inv(cov)).T  # whitening
    assert np.allclose(np.abs(A[:, :6]), np.abs(Lw @ pr.H_pose), rtol=1e-6)
