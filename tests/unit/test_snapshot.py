import numpy as np
import pytest

from lumenpose.fusion.errors import DegenerateGeometryError
from lumenpose.fusion.numerical import numerical_pose_jacobian
from lumenpose.fusion.snapshot import (
    cayley,
    ccd_fisher,
    ccd_ml_pose,
    ccd_residuals,
    ccd_two_stage,
    pnp,
    psd_one_emitter,
    psd_residuals,
    psd_two_emitters,
    rodrigues_transform,
    svd_transform,
)
from lumenpose.sensors.errors import InputError
from lumenpose.sensors.frames import (
    matrix_to_paper_euler,
    rot_x,
    rot_y,
    rot_z,
    rotation_angle,
    so3_exp,
    transform_to,
)
from lumenpose.sensors.layouts import ccd_paper_anchors, psd_paper_emitters
from lumenpose.sensors.lccd import LinearCcdSensor
from lumenpose.sensors.paper_tables import (
    CCD_POSES_SET,
    CCD_TABLE7_MM,
    CCD_TABLE8_DEG,
    ccd_pose_set,
)
from lumenpose.sensors.psd import PsdCamera

SENSOR = LinearCcdSensor.paper()
ANCHORS = ccd_paper_anchors()
CAM = PsdCamera.paper()
EMITTERS = psd_paper_emitters()


def view(R, t, sensor=SENSOR):
    r, valid = sensor.project(transform_to(R, t, ANCHORS))
    keep = valid.sum(axis=1) >= 3
    return ANCHORS[keep], r[keep]


@pytest.mark.parametrize("k", range(10))
def test_table6_poses_recovered_by_rodrigues_exactly_from_exact_readings(k):
    R, t = ccd_pose_set(k)
    X, U = view(R, t)
    Rr, tr = ccd_two_stage(SENSOR, X, U, "rodrigues")
    assert np.abs(tr - t).max() < 1e-9
    assert (
        np.rad2deg(
            np.abs(np.array(matrix_to_paper_euler(Rr)) - np.deg2rad(CCD_POSES_SET[k][1:]))
        ).max()
        < 1e-9
    )


def test_tables7_8_errors_as_small_as_the_papers_from_the_printed_anchor_grid():
    # Truth on the exact 5000/12 mm grid, solved with Table 2's printed (truncated)
    # coordinates: errors of the same size as Tables 7-8 (max 0.06 mm, 0.01 deg) or smaller.
    g = np.arange(1, 12, 2) * 5.0 / 12.0
    exact = np.array([[x, y, 3.0] for y in g for x in g])
    pos_err, ang_err = [], []
    for k in range(10):
        R, t = ccd_pose_set(k)
        r, valid = SENSOR.project(transform_to(R, t, exact))
        keep = valid.sum(axis=1) >= 3
        Rr, tr = ccd_two_stage(SENSOR, ANCHORS[keep], r[keep], "rodrigues")
        pos_err.append(np.abs(tr - t) * 1e3)
        ang_err.append(np.abs(np.rad2deg(matrix_to_paper_euler(Rr)) - CCD_POSES_SET[k][1:]))
    pos_err, ang_err = np.array(pos_err), np.array(ang_err)
    for i, axis in enumerate("xyz"):
        assert pos_err[:, i].max() <= CCD_TABLE7_MM[axis][0]
        assert pos_err[:, i].mean() <= CCD_TABLE7_MM[axis][1]
    for i, axis in enumerate(("pitch", "roll", "yaw")):
        assert ang_err[:, i].max() <= CCD_TABLE8_DEG[axis][0]
    assert pos_err.max() > 1e-3  # the grid mismatch really acted


def test_papers_0p01mm_reading_steps_would_give_mm_errors_not_table7():
    # Finding: readings quantised to the 0.01 mm the paper prints give pose errors of
    # millimetres (depth is weakly observed), ~100x Table 7, and consistent with the CRB.
    q = LinearCcdSensor.paper(pixel_pitch_m=1e-5)
    sigma = 1e-5 / np.sqrt(12)
    sq_err, bound = [], []
    for k in range(10):
        R, t = ccd_pose_set(k)
        X, U = view(R, t, q)
        _, tr = ccd_two_stage(q, X, U, "rodrigues", sigma_m=sigma)
        sq_err.append(np.sum((tr - t) ** 2))
        bound.append(np.trace(np.linalg.inv(ccd_fisher(SENSOR, R, t, X, sigma))[3:, 3:]))
    rms_mm = np.sqrt(np.mean(sq_err)) * 1e3
    assert rms_mm > 10 * CCD_TABLE7_MM["y"][0]
    assert 0.5 < rms_mm / (np.sqrt(np.mean(bound)) * 1e3) < 5.0


def test_rodrigues_linear_system_is_eq13():
    # one pair of points: (I - S) dX = (I + S) dx holds for the true (a, b, c)
    rng = np.random.default_rng(0)
    a, b, c = rng.normal(0, 0.3, 3)
    R = cayley(a, b, c)
    assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) == pytest.approx(1)
    S = np.array([[0, -c, -b], [c, 0, -a], [b, a, 0]])
    dx = rng.normal(size=3)
    dX = R @ dx
    assert np.allclose((np.eye(3) - S) @ dX, (np.eye(3) + S) @ dx)


def test_svd_and_rodrigues_agree_on_exact_points_and_svd_handles_180_deg():
    rng = np.random.default_rng(1)
    S = rng.normal(size=(6, 3))
    R = so3_exp([0.3, -0.5, 1.1])
    t = np.array([1.0, 2.0, 3.0])
    W = S @ R.T + t
    for solver in (rodrigues_transform, svd_transform):
        Re, te = solver(W, S)
        assert np.allclose(Re, R, atol=1e-10) and np.allclose(te, t, atol=1e-10)
    Rpi = rot_z(np.pi)
    Re, _ = svd_transform(S @ Rpi.T, S)
    assert rotation_angle(Re, Rpi) < 1e-9


@pytest.mark.parametrize(
    ("W", "S", "exc", "msg"),
    [
        (np.zeros((2, 3)), np.zeros((2, 3)), DegenerateGeometryError, ">= 3 points"),
        (
            np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]),
            np.eye(3),
            DegenerateGeometryError,
            "collinear",
        ),
        (np.eye(3), np.eye(4)[:, :3], InputError, "must match"),
        (np.array([[0, 0, np.nan], [1, 0, 0], [0, 1, 0]]), np.eye(3), InputError, "non-finite"),
        (np.eye(3)[:, :2], np.eye(3)[:, :2], InputError, r"shape \(N, 3\)"),
    ],
)
def test_degenerate_registration_input_raises(W, S, exc, msg):
    for solver in (rodrigues_transform, svd_transform):
        with pytest.raises(exc, match=msg):
            solver(W, S)


def test_ccd_residual_jacobian_matches_numerical():
    R, t = ccd_pose_set(6)
    X, U = view(R, t)
    R0 = R @ so3_exp([0.01, -0.02, 0.005])
    t0 = t + np.array([0.01, 0.0, -0.02])
    _, J = ccd_residuals(SENSOR, R0, t0, X, U, 1e-6)
    Jn = numerical_pose_jacobian(
        lambda Ri, ti: ccd_residuals(SENSOR, Ri, ti, X, U, 1e-6)[0], R0, t0
    )
    assert np.allclose(J, Jn, rtol=1e-5, atol=1e-3)


@pytest.mark.long  # ~4 s of CPU: make test-long (make test stays in 4 min)
def test_ml_pose_is_exact_and_efficient():
    R, t = ccd_pose_set(1)
    X, U = view(R, t)
    sol = ccd_ml_pose(SENSOR, X, U, 1e-6)
    assert np.abs(sol.t - t).max() < 1e-10 and rotation_angle(sol.R, R) < 1e-10
    crb = np.linalg.inv(ccd_fisher(SENSOR, R, t, X, 1e-6))
    assert np.allclose(sol.covariance, crb, rtol=1e-6)
    rng = np.random.default_rng(2)
    err_ml, err_rod = [], []
    for _ in range(150):
        Un = U + rng.normal(0, 1e-6, U.shape)
        s = ccd_ml_pose(SENSOR, X, Un, 1e-6)
        err_ml.append(np.sum((s.t - t) ** 2))
        _, tr = ccd_two_stage(SENSOR, X, Un, "rodrigues")
        err_rod.append(np.sum((tr - t) ** 2))
    rmse_ml, rmse_rod = np.sqrt(np.mean(err_ml)), np.sqrt(np.mean(err_rod))
    bound = np.sqrt(np.trace(R @ crb[3:, 3:] @ R.T))
    assert rmse_ml == pytest.approx(bound, rel=0.15)  # efficient (150 runs: +-12 %)
    assert rmse_rod > 1.2 * rmse_ml  # the paper's two-stage Rodrigues is not


def test_ml_pose_degenerate_input():
    R, t = ccd_pose_set(0)
    X, U = view(R, t)
    with pytest.raises(DegenerateGeometryError, match=">= 3 anchors"):
        ccd_ml_pose(SENSOR, X[:2], U[:2])
    with pytest.raises(InputError, match="shape"):
        ccd_ml_pose(SENSOR, X, U[:, :3])
    with pytest.raises(InputError, match="infinite"):
        ccd_ml_pose(SENSOR, X, np.where(np.isnan(U), np.inf, U))


# -- PSD -----------------------------------------------------------------------------------


def psd_pose(yaw=0.7, tilt=(0.0, 0.0), dx=0.1, dy=-0.2):
    R = rot_z(yaw) @ rot_x(tilt[0]) @ rot_y(tilt[1])
    t = np.array([3.758 + dx, 4.893 + dy, 2.274 - 2.478])
    return R, t


def test_psd_one_emitter_eqs_4_to_7():
    R, t = psd_pose(tilt=(0.05, -0.03))
    m = CAM.project(transform_to(R, t, EMITTERS[1]))
    assert np.allclose(psd_one_emitter(CAM, EMITTERS[1], m, R, t[2]), t, atol=1e-12)


def test_psd_two_emitters_eqs_8_to_13():
    E = EMITTERS[[1, 3]].copy()
    E[:, 2] = 2.274  # exactly coplanar, as the method assumes
    R, t = psd_pose(yaw=-2.5)
    m = CAM.project(transform_to(R, t, E))
    Re, te, H = psd_two_emitters(CAM, E, m)
    assert H == pytest.approx(2.478, abs=1e-9)
    assert rotation_angle(Re, R) < 1e-12 and np.allclose(te, t, atol=1e-9)
    Re, te, H = psd_two_emitters(CAM, E, m, height_m=2.478)
    assert np.allclose(te, t, atol=1e-9)
    with pytest.raises(DegenerateGeometryError, match="coincide"):
        psd_two_emitters(CAM, E[[0, 0]], m)


def test_pnp_dlt_plus_gauss_newton_recovers_pose_from_4_coplanar_emitters():
    for yaw, tilt in [(0.7, (0.0, 0.0)), (-2.0, (0.06, -0.04)), (3.0, (-0.1, 0.02))]:
        R, t = psd_pose(yaw, tilt)
        m = CAM.project(transform_to(R, t, EMITTERS))
        Re, te = pnp(EMITTERS, m, CAM)
        assert np.allclose(te, t, atol=1e-9) and rotation_angle(Re, R) < 1e-10


def test_pnp_non_coplanar_uses_3x4_dlt():
    rng = np.random.default_rng(3)
    E = np.column_stack([rng.uniform(3, 4.5, 8), rng.uniform(4, 5.5, 8), rng.uniform(1.5, 2.5, 8)])
    R, t = psd_pose(0.4, (0.05, 0.05))
    m = CAM.project(transform_to(R, t, E))
    Re, te = pnp(E, m, CAM)
    assert np.allclose(te, t, atol=1e-9) and rotation_angle(Re, R) < 1e-10


def test_psd_residual_jacobian_matches_numerical():
    R, t = psd_pose(1.0, (0.05, 0.0))
    m = CAM.project(transform_to(R, t, EMITTERS))
    _, J = psd_residuals(CAM, R, t, EMITTERS, m, 6.9e-6)
    Jn = numerical_pose_jacobian(
        lambda Ri, ti: psd_residuals(CAM, Ri, ti, EMITTERS, m, 6.9e-6)[0], R, t
    )
    assert np.allclose(J, Jn, rtol=1e-5, atol=1e-2)


def test_pnp_degenerate_input():
    R, t = psd_pose()
    m = CAM.project(transform_to(R, t, EMITTERS))
    with pytest.raises(DegenerateGeometryError, match=">= 4 emitters"):
        pnp(EMITTERS[:3], m[:3], CAM)
    with pytest.raises(InputError, match="equal length"):
        pnp(EMITTERS, m[:3], CAM)
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        line = np.column_stack([np.linspace(3, 4, 4), np.full(4, 4.9), np.full(4, 2.27)])
        pnp(line, CAM.project(transform_to(R, t, line)), CAM)
    Re, te = pnp(EMITTERS[:3], m[:3], CAM, init=(R @ so3_exp([0.01, 0, 0]), t + 0.01))
    assert np.allclose(te, t, atol=1e-8)
