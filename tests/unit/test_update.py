"""The EKF's compiled update (lumenpose.fusion.update) against filterpy's dense Joseph form."""

import numpy as np
import pytest
from filterpy import kalman

from lumenpose.fusion import update

RNG = np.random.default_rng(5)


POSE = np.arange(6)
POSE_DT = np.r_[np.arange(6), 15]  # the pose and the optical-IMU time offset (16 states)


def _case(k: int, cols=POSE):
    n = 1 + cols.max() if cols.max() >= 15 else 15
    A = RNG.normal(size=(n, n))
    P = A @ A.T * 1e-6 + np.eye(n) * 1e-9
    Hc = RNG.normal(size=(k, len(cols)))
    B = RNG.normal(size=(k, k)) * 1e-4
    R = B @ B.T + np.eye(k) * 1e-8  # correlated rows (a surveyed anchor's error)
    y = RNG.normal(size=k) * 1e-3
    return P, Hc, y, R


@pytest.mark.parametrize("cols", [POSE, POSE_DT], ids=["pose", "pose+dt"])
@pytest.mark.parametrize("k", [1, 2, 4, 8])
def test_joseph_update_is_filterpys(k, cols):
    P, Hc, y, R = _case(k, cols)
    H = np.zeros((k, len(P)))
    H[:, cols] = Hc
    x_ref, P_ref = kalman.update(np.zeros(len(P)), P, y, R, H)
    dx, P_new = update.joseph_update(P, Hc, cols, y, R)
    assert np.allclose(dx, x_ref, rtol=1e-10, atol=1e-12 * np.abs(x_ref).max())
    assert np.allclose(P_new, P_ref, rtol=1e-9, atol=1e-12 * np.abs(P_ref).max())
    assert np.array_equal(P_new, P_new.T)  # symmetric by construction
    assert np.linalg.eigvalsh(P_new).min() > 0


@pytest.mark.parametrize("cols", [POSE, POSE_DT], ids=["pose", "pose+dt"])
@pytest.mark.parametrize("dof", [1, 2])
def test_block_nis_is_each_blocks_own(dof, cols):
    P, Hc, y, R = _case(4, cols)
    nis = update.block_nis(P, Hc, cols, y, R, dof)
    assert nis.shape == (4 // dof,)
    for j in range(4 // dof):
        sl = slice(dof * j, dof * j + dof)
        S = Hc[sl] @ P[np.ix_(cols, cols)] @ Hc[sl].T + R[sl, sl]
        assert nis[j] == pytest.approx(y[sl] @ np.linalg.solve(S, y[sl]), rel=1e-10)


def test_joseph_update_refuses_an_indefinite_innovation_covariance():
    P, H6, y, R = _case(2)
    with pytest.raises(np.linalg.LinAlgError):
        update.joseph_update(P * 0.0, H6, POSE, y, -R)


@pytest.mark.parametrize("dof", [1, 2])
def test_gated_update_is_the_gate_then_the_update_of_the_blocks_that_pass(dof):
    """One call: each block's NIS as block_nis gives it, accepted if usable and under the
    threshold, and the accepted rows' Joseph update, to the last bit."""
    P, Hc, y, R = _case(4 * dof)
    y[dof : 2 * dof] *= 1e3  # the second block far outside the gate
    usable = np.array([True, True, True, False])  # the fourth behind the sensor
    nis_ref = update.block_nis(P, Hc, POSE, y, R, dof)
    threshold = float(np.sort(nis_ref)[2]) * 1.01  # the three smallest pass the gate
    nis, ok, dx, P_new, pred = update.gated_update(P, Hc, POSE, y, R, dof, threshold, usable)
    np.testing.assert_array_equal(nis, nis_ref)
    A = Hc @ P[np.ix_(POSE, POSE)] @ Hc.T  # each block's prediction covariance and R, packed
    for j in range(4):
        a = A[j * dof : (j + 1) * dof, j * dof : (j + 1) * dof]
        r = R[j * dof : (j + 1) * dof, j * dof : (j + 1) * dof]
        want = [a[0, 0], 0.0, 0.0, r[0, 0], 0.0, 0.0] if dof == 1 else [
            a[0, 0], a[0, 1], a[1, 1], r[0, 0], r[0, 1], r[1, 1]]  # fmt: skip
        np.testing.assert_allclose(pred[j], want, rtol=1e-12)
    np.testing.assert_array_equal(ok, usable & (nis_ref <= threshold))
    assert not ok[1] and not ok[3] and ok.sum() >= 1
    rows = np.flatnonzero(np.repeat(ok, dof))
    dx_ref, P_ref = update.joseph_update(P, Hc[rows], POSE, y[rows], R[np.ix_(rows, rows)])
    np.testing.assert_array_equal(dx, dx_ref)
    np.testing.assert_array_equal(P_new, P_ref)
    # none passes: nothing moves
    nis, ok, dx, P_same, _ = update.gated_update(P, Hc, POSE, y, R, dof, 0.0, usable)
    assert not ok.any() and not dx.any() and P_same is P
