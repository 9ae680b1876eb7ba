"""The EKF's compiled update (lumenpose.fusion.update) against filterpy's dense Joseph form."""

import numpy as np
import pytest
from filterpy import kalman

from lumenpose.fusion import update

RNG = np.random.default_rng(5)


def _case(k: int):
    A = RNG.normal(size=(15, 15))
    P = A @ A.T * 1e-6 + np.eye(15) * 1e-9
    H6 = RNG.normal(size=(k, 6))
    B = RNG.normal(size=(k, k)) * 1e-4
    R = B @ B.T + np.eye(k) * 1e-8  # correlated rows (a surveyed anchor's error)
    y = RNG.normal(size=k) * 1e-3
    return P, H6, y, R


@pytest.mark.parametrize("k", [1, 2, 4, 8])
def test_joseph_update_is_filterpys(k):
    P, H6, y, R = _case(k)
    H = np.zeros((k, 15))
    H[:, :6] = H6
    x_ref, P_ref = kalman.update(np.zeros(15), P, y, R, H)
    dx, P_new = update.joseph_update(P, H6, y, R)
    assert np.allclose(dx, x_ref, rtol=1e-10, atol=1e-12 * np.abs(x_ref).max())
    assert np.allclose(P_new, P_ref, rtol=1e-9, atol=1e-12 * np.abs(P_ref).max())
    assert np.array_equal(P_new, P_new.T)  # symmetric by construction
    assert np.linalg.eigvalsh(P_new).min() > 0


@pytest.mark.parametrize("dof", [1, 2])
def test_block_nis_is_each_blocks_own(dof):
    P, H6, y, R = _case(4)
    nis = update.block_nis(P, H6, y, R, dof)
    assert nis.shape == (4 // dof,)
    for j in range(4 // dof):
        sl = slice(dof * j, dof * j + dof)
        S = H6[sl] @ P[:6, :6] @ H6[sl].T + R[sl, sl]
        assert nis[j] == pytest.approx(y[sl] @ np.linalg.solve(S, y[sl]), rel=1e-10)


def test_joseph_update_refuses_an_indefinite_innovation_covariance():
    P, H6, y, R = _case(2)
    with pytest.raises(np.linalg.LinAlgError):
        update.joseph_update(P * 0.0, H6, y, -R)
