"""The noise the EKF adapts, told apart: the IMU's process-noise scale and each sensor's
reading-noise scale, from the innovations.

A stated sigma is rarely the true error. A reading's (survey error, timing, lens) and the
IMU's (a mounted part's noise above its datasheet, vibration, filtering) both show in the
innovations, and a scale on ``R`` alone explains both as reading noise: the filter then
weights good readings down and coasts on an IMU it trusts too much. The two have different
signatures. Block ``i``'s innovation ``y_i = z_i - h_i`` has the model covariance

    S_i = A_i + B_i,    A_i = H_i P^- H_i^T  (the prediction's),   B_i = lambda_k R_i,

and the share ``A_i / S_i`` differs from block to block (an anchor's geometry, the time
since the last reading, a dimension the last readings fixed or not). With the true
covariance ``alpha A_i + beta_k B_i`` (``alpha``: how much the prediction is understated,
``beta_k``: sensor ``k``'s readings), the two are variance components of one likelihood,
estimated jointly over a window of blocks (the covariance-matching view of R. K. Mehra,
"Approaches to adaptive filtering", *IEEE TAC* 17(5), 1972, doi:10.1109/TAC.1972.1100100;
the variational-Bayes filters with both covariances unknown, Y. Huang et al., "A Novel
Adaptive Kalman Filter With Inaccurate Process and Measurement Noise Covariance
Matrices", *IEEE TAC* 63(2), 2018, doi:10.1109/TAC.2017.2730480, estimate the same pair).
The innovations are taken as Student-t (K. L. Lange, R. J. A. Little, J. M. G. Taylor,
"Robust statistical modeling using the t distribution", *JASA* 84(408), 1989,
doi:10.2307/2290063): each block weighted ``w_i = (nu + d) / (nu + y_i^T S_i^-1 y_i)``,
and the likelihood's fixed point (Harville's ML iteration for variance components)

    theta_j <- theta_j N_j / D_j,   N_j = sum_i w_i y_i^T S_i^-1 C_ij S_i^-1 y_i / c_d,
                                    D_j = sum_i tr(S_i^-1 C_ij)

(``C_i,alpha = A_i``, ``C_i,beta_k = B_i`` for sensor ``k``'s blocks; ``c_d = E[w m] / d``
for ``m ~ chi2(d)`` makes the weighted statistic unbiased for Gaussian innovations) solved
at each look; blocks whose NIS exceeds ``TRIM`` times their sensor's median are left out
(a gross outlier's pull is bounded by the weights, not removed). The Fisher information
``F_jl = 1/2 sum_i tr(S_i^-1 C_ij S_i^-1 C_il)`` gives each estimate's standard error.

A look every ``every`` blocks moves the IMU's process-noise scale ``q`` (``Q_eff = q Q``:
white noise and bias random walk alike) by ``alpha`` and each sensor's ``lambda`` by its
``beta``, each when it is off 1 by more than the deadband and by three of its standard
errors: no move on a window that cannot tell them apart (a prediction share of a few per
cent, as a Lighthouse deck's sweeps can have, leaves ``alpha`` unidentified). Both scales
have floors: ``q >= 1`` (the datasheet's noise is a floor, not a guess) and ``lambda >=
floor`` (1, or the sensor's calibrated ``noise_scale``); a step up is at most
``MAX_STEP`` (a state error, not noise, may be behind a burst), and so is a step down
when the other scale moves up in the same look (the two estimates are anti-correlated:
one look must not hand all the blame from one to the other); ``q`` takes half its step,
in log (the prediction follows ``q`` with a lag: the full step overshoots). The window's
blocks are then rescaled as if the new scales had been in use.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: the Student-t's degrees of freedom: heavy enough tails that a 5 % outlier rate moves a
#: scale by a few per cent, light enough that matched Gaussian data lose ~10 % efficiency
NU = 4.0
#: a block whose NIS is this many times its sensor's median is a gross outlier (a
#: Gaussian's share above it: ~0.3 %), left out: the t-weights bound an outlier's pull, but
#: 5 % of them would still move a scale by ~30 %
TRIM = 20.0


#: ``c_d = E[w m] / d`` for ``m ~ chi2(d)``, ``w = (nu + d) / (nu + m)``, at d = 1, 2 and
#: nu = NU (index 0 unused): the integrals, written out (a test integrates them again)
_C_D = np.array([1.0, 0.7863077071194533, 0.8320282986706644])

# the ring's columns: dof, key, y (2), A (3: a00, a01, a11), B (3)
_DOF, _KEY, _Y, _A, _B, _WIDTH = 0, 1, 2, 4, 7, 10


class NoiseScale:
    """One sensor's (or one (sensor, anchor)'s) reading-noise scale ``lambda``
    (``R_eff = lambda R``), within ``[floor, lambda_max]``; :class:`NoiseSplit` moves it."""

    __slots__ = ("dof", "lambda_max", "floor", "value")

    def __init__(self, dof: int, lambda_max: float = 1e6, floor: float = 1.0):
        self.dof, self.lambda_max, self.floor = dof, lambda_max, floor
        self.value = floor

    def copy(self) -> NoiseScale:
        c = NoiseScale.__new__(NoiseScale)
        c.dof, c.lambda_max, c.floor, c.value = self.dof, self.lambda_max, self.floor, self.value
        return c


class NoiseSplit:
    """The window of blocks ``(y, A, B)`` and the IMU's process-noise scale ``q``; each
    look moves ``q`` and the readings' scales (module docstring). ``copy()`` for the
    filter's checkpoints (one array copy)."""

    MAX_STEP = 4.0

    __slots__ = ("window", "every", "deadband", "q", "q_max", "keys", "_index", "_ring",
                 "_len", "_at", "_n")  # fmt: skip

    def __init__(self, window: int = 400, every: int = 50, deadband: float = 1.4,
                 q_max: float = 1e4, q: float = 1.0):  # fmt: skip
        self.window, self.every, self.deadband = window, every, deadband
        self.q, self.q_max = q, q_max
        self.keys: list = []  # the scales' keys, by their index in the ring
        self._index: dict = {}  # key -> its index
        self._ring = np.zeros((window, _WIDTH))
        self._len = self._at = self._n = 0

    def copy(self) -> NoiseSplit:
        c = NoiseSplit.__new__(NoiseSplit)
        c.window, c.every, c.deadband = self.window, self.every, self.deadband
        c.q, c.q_max, c.keys, c._index = self.q, self.q_max, self.keys, dict(self._index)
        c._ring, c._len, c._at, c._n = self._ring.copy(), self._len, self._at, self._n
        return c

    def observe(self, y: np.ndarray, AB: np.ndarray, dof: int, keys: list, use: np.ndarray,
                scales: dict) -> None:  # fmt: skip
        """Add the blocks ``use`` of one update: innovations ``y`` (rows), their
        prediction and reading covariances ``AB`` (``(n_blocks, 6)``: ``a00, a01, a11``
        of ``H P H^T`` and ``b00, b01, b11`` of ``lambda R`` per block, as
        :func:`lumenpose.fusion.update.gated_update` gives them), their scales' ``keys``;
        may move ``q`` and ``scales[key].value``."""
        index = self._index
        if len(index) == 1 and keys[0] in index and (len(keys) == 1 or keys[-1] == keys[0]):
            ks = np.zeros(len(keys), dtype=np.int64)  # one sensor's blocks (the usual)
        else:
            ks = np.array([index.setdefault(key, len(index)) for key in keys], dtype=np.int64)
            if len(index) > len(self.keys):
                self.keys = list(index)
        w = self.window
        n = _write(self._ring, self._at, dof, ks, y, AB, use)
        self._at = (self._at + n) % w
        self._len = min(self._len + n, w)
        self._n += n
        if self._n >= self.every and self._len >= w // 4:
            self._n = 0
            self._look(scales)

    def _look(self, scales: dict) -> None:
        ring = self._ring[: self._len]
        n_keys = len(self.keys)
        lo = np.empty(1 + n_keys)  # the floors, as a multiple of the scales in use
        lo[0] = 1.0 / self.q
        for k, key in enumerate(self.keys):
            s = scales[key]
            lo[1 + k] = s.floor / s.value
        theta, F = _fit(ring, n_keys, lo, _C_D, NU)
        try:
            se = np.sqrt(np.maximum(np.diag(np.linalg.inv(F)), 0.0))
        except np.linalg.LinAlgError:
            return
        steps = np.ones(1 + n_keys)
        for i in range(1 + n_keys):
            t = theta[i]
            if 1.0 / self.deadband <= t <= self.deadband or abs(t - 1.0) < 3.0 * se[i]:
                continue
            steps[i] = min(t, self.MAX_STEP)
        if np.all(steps == 1.0):
            return
        if np.any((steps[1:] - 1.0) * (steps[0] - 1.0) < 0.0):  # the blame changes hands
            steps = np.maximum(steps, 1.0 / self.MAX_STEP)
        if steps[0] != 1.0:  # half the step, in log: the prediction follows q with a lag
            new = min(max(self.q * math.sqrt(steps[0]), 1.0), self.q_max)
            steps[0] = new / self.q
            self.q = new
        for k, key in enumerate(self.keys):
            if steps[1 + k] != 1.0:
                s = scales[key]
                new = min(max(s.value * steps[1 + k], s.floor), s.lambda_max)
                steps[1 + k] = new / s.value
                s.value = new
        ring[:, _A : _A + 3] *= steps[0]  # as if scaled then
        ring[:, _B : _B + 3] *= steps[1 + ring[:, _KEY].astype(np.int64)][:, None]


def compile_kernels() -> None:
    """Compile (or load) this module's kernels on a small window: a node does it before
    its first record (``warm_up_estimators``), not at its first look (seconds)."""
    split, scales = NoiseSplit(window=8, every=1), {"k": NoiseScale(1)}
    AB = np.tile([1.0, 0.0, 1.0, 1.0, 0.0, 1.0], (4, 1))
    use = np.ones(4, dtype=bool)
    for _ in range(2):
        split.observe(np.ones(4), AB, 1, ["k"] * 4, use, scales)
        split.observe(np.ones(8), AB, 2, ["k"] * 4, use, scales)
    AB[0] = 0.0  # a singular block is left out, not divided by
    split.observe(np.ones(8), AB, 2, ["k"] * 4, use, scales)


@njit(cache=True)
def _write(ring, at, dof, ks, y, AB, use):
    """The blocks ``use`` into the ring from row ``at`` on (wrapping); returns how many."""
    w = ring.shape[0]
    n = 0
    for j in range(ks.shape[0]):
        if not use[j]:
            continue
        row = ring[(at + n) % w]
        row[0], row[1] = dof, ks[j]
        row[2] = y[j * dof]
        row[3] = y[j * dof + 1] if dof == 2 else 0.0
        for c in range(6):
            row[4 + c] = AB[j, c]
        n += 1
    return n


@njit(cache=True)
def _gross(ring, n_keys, trim):
    """The blocks whose NIS per dof (at the scales in use) exceeds ``trim`` times the
    median of their key's: gross outliers, left out of the fit (a whole sensor's
    readings 30x off moves its median with them, and none is left out)."""
    n = ring.shape[0]
    u = np.empty(n)
    for i in range(n):
        d = int(ring[i, 0])
        if d == 1:
            s = ring[i, 4] + ring[i, 7]
            u[i] = ring[i, 2] ** 2 / s if s > 0.0 else np.inf
        else:
            s00, s01 = ring[i, 4] + ring[i, 7], ring[i, 5] + ring[i, 8]
            s11 = ring[i, 6] + ring[i, 9]
            det = s00 * s11 - s01 * s01
            y0, y1 = ring[i, 2], ring[i, 3]
            nis = s11 * y0 * y0 - 2 * s01 * y0 * y1 + s00 * y1 * y1
            u[i] = nis / det / 2.0 if det > 0.0 else np.inf
    out = np.zeros(n, dtype=np.bool_)
    for k in range(n_keys):
        mine = ring[:, 1] == k
        if not mine.any():
            continue
        limit = trim * max(np.median(u[mine]), 0.5)
        for i in range(n):
            if mine[i] and not u[i] <= limit:
                out[i] = True
    return out


@njit(cache=True)
def _fit(ring, n_keys, lo, c_d, nu, iterations=40):
    """``(theta, F)``: the Student-t variance components of the module docstring over the
    ring's blocks but the gross outliers (:func:`_gross`), ``theta = [alpha, beta_0..]``
    from 1, each kept at or above ``lo``, and the Fisher information at them.

    The iteration is the likelihood's multiplicative fixed point (ML/REML variance
    components, Harville 1977), ``theta_j <- theta_j N_j / D_j`` with ``N_j = sum_i w_i
    y_i^T S_i^-1 C_ij S_i^-1 y_i / c_d`` and ``D_j = sum_i tr(S_i^-1 C_ij)``: at ``N_j =
    D_j`` the score ``g_j`` is zero; it stays positive and, unlike a Newton step, does not
    overshoot from far away (a sensor 30x off)."""
    m = 1 + n_keys
    theta = np.ones(m)
    gross = _gross(ring, n_keys, TRIM)
    for _ in range(iterations):
        N, D, F = _moments(ring, gross, theta, c_d, nu)
        change = 0.0
        for j in range(m):
            if D[j] > 0.0:
                new = max(theta[j] * N[j] / D[j], lo[j])
                change = max(change, abs(new / theta[j] - 1.0))
                theta[j] = new
        if change < 1e-3:
            break
    N, D, F = _moments(ring, gross, theta, c_d, nu)
    for k in range(1, m):
        if F[k, k] <= 0.0:  # a key with no block in the window
            F[k, k] = 1.0
    return theta, F


@njit(cache=True)
def _moments(ring, gross, theta, c_d, nu):
    """``(N, D, F)`` of :func:`_fit` at ``theta``."""
    m = theta.shape[0]
    N, D, F = np.zeros(m), np.zeros(m), np.zeros((m, m))
    for i in range(ring.shape[0]):
        if gross[i]:
            continue
        d = int(ring[i, 0])
        k = 1 + int(ring[i, 1])
        al, be = theta[0], theta[k]
        if d == 1:
            a, b, y = ring[i, 4], ring[i, 7], ring[i, 2]
            s = al * a + be * b
            if not s > 0.0:
                continue
            mm = y * y / s
            wt = (nu + 1.0) / (nu + mm) / c_d[1]
            ua, ub = a / s, b / s
            N[0] += wt * mm * ua
            N[k] += wt * mm * ub
            D[0] += ua
            D[k] += ub
            F[0, 0] += 0.5 * ua * ua
            F[0, k] += 0.5 * ua * ub
            F[k, k] += 0.5 * ub * ub
        else:
            a00, a01, a11 = ring[i, 4], ring[i, 5], ring[i, 6]
            b00, b01, b11 = ring[i, 7], ring[i, 8], ring[i, 9]
            s00, s01, s11 = al * a00 + be * b00, al * a01 + be * b01, al * a11 + be * b11
            det = s00 * s11 - s01 * s01
            if not det > 0.0:
                continue
            i00, i01, i11 = s11 / det, -s01 / det, s00 / det  # S^-1
            y0, y1 = ring[i, 2], ring[i, 3]
            v0, v1 = i00 * y0 + i01 * y1, i01 * y0 + i11 * y1  # S^-1 y
            mm = y0 * v0 + y1 * v1
            wt = (nu + 2.0) / (nu + mm) / c_d[2]
            qa = v0 * (a00 * v0 + a01 * v1) + v1 * (a01 * v0 + a11 * v1)
            qb = v0 * (b00 * v0 + b01 * v1) + v1 * (b01 * v0 + b11 * v1)
            # M = S^-1 C (2 x 2), for C = A and C = B
            ma00, ma01 = i00 * a00 + i01 * a01, i00 * a01 + i01 * a11
            ma10, ma11 = i01 * a00 + i11 * a01, i01 * a01 + i11 * a11
            mb00, mb01 = i00 * b00 + i01 * b01, i00 * b01 + i01 * b11
            mb10, mb11 = i01 * b00 + i11 * b01, i01 * b01 + i11 * b11
            N[0] += wt * qa
            N[k] += wt * qb
            D[0] += ma00 + ma11
            D[k] += mb00 + mb11
            F[0, 0] += 0.5 * (ma00 * ma00 + 2 * ma01 * ma10 + ma11 * ma11)
            F[0, k] += 0.5 * (ma00 * mb00 + ma01 * mb10 + ma10 * mb01 + ma11 * mb11)
            F[k, k] += 0.5 * (mb00 * mb00 + 2 * mb01 * mb10 + mb11 * mb11)
    for k in range(1, m):
        F[k, 0] = F[0, k]
    return N, D, F
