"""The EKF's measurement update on rows with few non-zero columns, compiled with numba.

Every optical model here (``lumenpose.fusion.models``) measures the pose (and, when the
filter estimates it, the optical-IMU time offset) alone: its rows of ``H`` are zero but in
the columns ``cols`` (the pose's ``[omega, v]``, 0..5, and the offset's), the velocity and
bias columns zero. With ``Hc`` those columns and ``A = P H^T = P[:, cols] Hc^T`` (n x k)
the update is

    S  = Hc P[cols, cols] Hc^T + R                      innovation covariance
    K  = A S^-1                                         gain
    dx = K y                                            (prior error mean zero)
    P+ = (I - K H) P (I - K H)^T + K R K^T              Joseph form
       = P - K A^T - A K^T + K S K^T

- filterpy's ``kalman.update`` algebra (docs/design.md: Joseph form) at rank k instead of
  through dense 15 x 15 products, and compiled: the same numbers to 1e-10 (tested against
  filterpy); what that is worth is in ``benchmarks/fusion_speed.py``.
- ``K S K^T`` is computed as written, not folded into ``A K^T``: the Joseph form's
  point is to stay symmetric positive semi-definite when ``K`` is not exactly optimal.
- The result is symmetrised exactly (upper triangle mirrored).

:func:`block_nis` gives each block of ``dof`` rows its own chi-square statistic against its
marginal ``S`` (a CCD unit: 1 row; a PSD emitter: 2), for gating before the update.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _pht(P: np.ndarray, H: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """``A = P[:, cols] H^T`` (n, k)."""
    n, k = P.shape[0], H.shape[0]
    A = np.empty((n, k))
    for i in range(n):
        for r in range(k):
            s = 0.0
            for c in range(cols.shape[0]):
                s += P[i, cols[c]] * H[r, c]
            A[i, r] = s
    return A


@njit(cache=True)
def _solve_right(S: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``A S^-1`` for symmetric positive-definite ``S`` (k x k), by Cholesky ``S = L L^T``
    (written out: LAPACK's call overhead exceeds the work at k <= 8)."""
    k = S.shape[0]
    L = np.zeros((k, k))
    for j in range(k):
        d = S[j, j]
        for c in range(j):
            d -= L[j, c] * L[j, c]
        if d <= 0.0:
            raise np.linalg.LinAlgError("innovation covariance is not positive definite")
        L[j, j] = np.sqrt(d)
        for i in range(j + 1, k):
            v = S[i, j]
            for c in range(j):
                v -= L[i, c] * L[j, c]
            L[i, j] = v / L[j, j]
    X = A.copy()  # rows x: solve x S = a, i.e. L L^T x^T = a^T
    for i in range(X.shape[0]):
        for j in range(k):  # forward: L w = a
            v = X[i, j]
            for c in range(j):
                v -= L[j, c] * X[i, c]
            X[i, j] = v / L[j, j]
        for j in range(k - 1, -1, -1):  # back: L^T x = w
            v = X[i, j]
            for c in range(j + 1, k):
                v -= L[c, j] * X[i, c]
            X[i, j] = v / L[j, j]
    return X


@njit(cache=True)
def block_nis(
    P: np.ndarray, H: np.ndarray, cols: np.ndarray, y: np.ndarray, R: np.ndarray, dof: int
) -> np.ndarray:
    """NIS ``y_j^T S_jj^-1 y_j`` of each block ``j`` of ``dof`` rows (``dof`` 1 or 2)."""
    A = _pht(P, H, cols)
    n = y.shape[0] // dof
    out = np.empty(n)
    pred = np.empty((n, 6))
    for j in range(n):
        out[j] = _nis_of_block(A, H, cols, y, R, dof, j * dof, pred[j])
    return out


@njit(cache=True)
def _nis_of_block(A, H, cols, y, R, dof, a, pred):
    """``y_j^T S_jj^-1 y_j`` of the block of ``dof`` rows from row ``a`` (``A = P H^T``);
    ``pred`` gets its prediction covariance ``H_j P H_j^T`` and its ``R_jj``, packed
    ``[a00, a01, a11, r00, r01, r11]`` (dof 1: ``[a00, 0, 0, r00, 0, 0]``)."""
    S = np.empty((dof, dof))
    for r in range(dof):
        for q in range(dof):
            s = 0.0
            for c in range(cols.shape[0]):
                s += H[a + r, c] * A[cols[c], a + q]
            S[r, q] = s
    pred[0] = S[0, 0]
    pred[1] = S[0, 1] if dof == 2 else 0.0
    pred[2] = S[1, 1] if dof == 2 else 0.0
    pred[3] = R[a, a]
    pred[4] = R[a, a + 1] if dof == 2 else 0.0
    pred[5] = R[a + 1, a + 1] if dof == 2 else 0.0
    for r in range(dof):
        for q in range(dof):
            S[r, q] += R[a + r, a + q]
    if dof == 1:
        return y[a] * y[a] / S[0, 0]
    det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]  # 2 x 2 inverse in closed form
    y0, y1 = y[a], y[a + 1]
    return (S[1, 1] * y0 * y0 - (S[0, 1] + S[1, 0]) * y0 * y1 + S[0, 0] * y1 * y1) / det


@njit(cache=True)
def joseph_update(
    P: np.ndarray, H: np.ndarray, cols: np.ndarray, y: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(dx, P+)`` of one update with rows ``H`` in the columns ``cols`` (zero elsewhere),
    innovation ``y`` and noise ``R``."""
    n, k = P.shape[0], H.shape[0]
    A = _pht(P, H, cols)
    S = R.copy()
    for r in range(k):
        for q in range(k):
            s = 0.0
            for c in range(cols.shape[0]):
                s += H[r, c] * A[cols[c], q]
            S[r, q] += s
    K = _solve_right(S, A)
    dx = np.zeros(n)
    for i in range(n):
        for r in range(k):
            dx[i] += K[i, r] * y[r]
    KS = np.zeros((n, k))
    for i in range(n):
        for r in range(k):
            for q in range(k):
                KS[i, r] += K[i, q] * S[q, r]
    P2 = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            s = P[i, j]
            for r in range(k):
                s += KS[i, r] * K[j, r] - K[i, r] * A[j, r] - A[i, r] * K[j, r]
            P2[i, j] = s
            P2[j, i] = s
    return dx, P2


@njit(cache=True)
def gated_update(P, H, cols, y, R, dof, threshold, usable):
    """The gate and the update in one call: ``(nis, ok, dx, P+, pred)``.

    Each block ``j`` of ``dof`` rows is tested on its own, ``nis_j = y_j^T S_jj^-1 y_j``
    (:func:`block_nis`), and accepted if ``usable[j]`` and ``nis_j <= threshold``; the
    accepted blocks' rows make one Joseph update (:func:`joseph_update`, the same numbers);
    with none accepted ``dx = 0`` and ``P+`` is ``P`` itself. ``pred[j]``: block ``j``'s
    prediction covariance ``H_j P H_j^T`` and its ``R_jj``, packed (:func:`_nis_of_block`),
    for the noise split (:mod:`lumenpose.fusion.adaptive`)."""
    n = P.shape[0]
    A = _pht(P, H, cols)
    n_blocks = y.shape[0] // dof
    nis = np.empty(n_blocks)
    pred = np.empty((n_blocks, 6))
    ok = np.zeros(n_blocks, dtype=np.bool_)
    n_ok = 0
    for j in range(n_blocks):
        nis[j] = _nis_of_block(A, H, cols, y, R, dof, j * dof, pred[j])
        if usable[j] and nis[j] <= threshold:
            ok[j] = True
            n_ok += 1
    if n_ok == 0:
        return nis, ok, np.zeros(n), P, pred
    if n_ok == n_blocks:
        dx, P2 = joseph_update(P, H, cols, y, R)
        return nis, ok, dx, P2, pred
    rows = np.empty(n_ok * dof, dtype=np.int64)
    m = 0
    for j in range(n_blocks):
        if ok[j]:
            for r in range(dof):
                rows[m] = j * dof + r
                m += 1
    Hs = np.empty((rows.shape[0], H.shape[1]))
    ys = np.empty(rows.shape[0])
    Rs = np.empty((rows.shape[0], rows.shape[0]))
    for i in range(rows.shape[0]):
        Hs[i] = H[rows[i]]
        ys[i] = y[rows[i]]
        for q in range(rows.shape[0]):
            Rs[i, q] = R[rows[i], rows[q]]
    dx, P2 = joseph_update(P, Hs, cols, ys, Rs)
    return nis, ok, dx, P2, pred
