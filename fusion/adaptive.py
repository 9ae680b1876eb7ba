"""A sensor's noise scale, estimated from its innovations.

A reading's stated sigma is rarely its true error: survey error, timing, lens and a truth
that the IMU does not quite agree with all add to it. With a 1 um sigma stated and 30 um
true, every innovation is ~30 sigma: the gate rejects them, the filter coasts on the IMU,
and diverges. Here each sensor kind's ``R`` is scaled by ``lambda`` (``R_eff = lambda R``;
the gate and the update both use ``R_eff``), and ``lambda`` follows the innovations.

Estimator: the normalised innovation squared of each block, ``u = y^T S^-1 y / dof`` with
``S = H P H^T + lambda R``, is ``chi2(dof) / dof`` when the model is right. Over the last
``window`` blocks (accepted and rejected: a sensor whose every reading is rejected must
still be heard), the scale moves by the ratio of the median of ``u`` to the median of
``chi2(dof) / dof``,

    lambda <- lambda * m,   m = median(u) / (chi2.median(dof) / dof),

whenever ``m`` leaves ``[1 / deadband, deadband]`` (the sample median of a matched window
wanders by ~10 %: no false moves), clamped to ``[floor, lambda_max]``. The median is
robust: up to half the window may be outliers (a 5 % outlier rate moves it by ~6 %, inside
the deadband), where a mean (Sage-Husa, or a variational-Bayes inverse-Gamma update) would
take every outlier into the scale. ``lambda`` never goes below ``floor`` (1, or the
sensor's calibrated ``noise_scale``): a stated sigma is a floor, not a guess to be
sharpened. When the prediction, not the reading, is the problem
(``H P H^T`` too small), ``lambda`` grows as well and keeps ``S`` honest: the innovation's
total covariance is what the gate needs.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2


class NoiseScale:
    """The scale of one sensor kind's ``R``; ``copy()`` for the filter's checkpoints (the
    window is a ring of floats: a copy is one array copy)."""

    MAX_STEP = 4.0  # the most one look may grow the scale by

    __slots__ = ("dof", "window", "every", "deadband", "lambda_max", "floor", "value", "_u",
                 "_len", "_at", "_n")  # fmt: skip

    def __init__(
        self,
        dof: int,
        window: int = 400,
        every: int = 25,
        deadband: float = 1.4,
        lambda_max: float = 1e6,
        floor: float = 1.0,
    ):
        self.dof, self.window, self.every = dof, window, every
        self.deadband, self.lambda_max, self.floor = deadband, lambda_max, floor
        self.value = floor
        self._u = np.empty(window)  # the last ``window`` u, a ring: the next goes at _at
        self._len = 0
        self._at = 0
        self._n = 0  # blocks since the last look

    def copy(self) -> NoiseScale:
        c = NoiseScale.__new__(NoiseScale)
        c.dof, c.window, c.every = self.dof, self.window, self.every
        c.deadband, c.lambda_max, c.value = self.deadband, self.lambda_max, self.value
        c.floor = self.floor
        c._u, c._len, c._at, c._n = self._u.copy(), self._len, self._at, self._n
        return c

    def observe(self, nis: list[float]) -> None:
        """The blocks' NIS (computed with the current ``lambda``); may move ``lambda``."""
        u, w, d = self._u, self.window, self.dof
        for x in nis:
            u[self._at] = x / d
            self._at = (self._at + 1) % w
        self._len = min(self._len + len(nis), w)
        self._n += len(nis)
        if self._n < self.every or self._len < w // 4:
            return
        self._n = 0
        m = float(np.median(u[: self._len])) / _MEDIAN[d]
        if 1.0 / self.deadband <= m <= self.deadband:
            return
        m = min(m, self.MAX_STEP)  # a state error, not the noise, may be behind a burst
        new = min(max(self.value * m, self.floor), self.lambda_max)
        step = new / self.value
        if step == 1.0:
            return
        self.value = new
        u[: self._len] /= step  # as if scaled then


_MEDIAN = {d: float(chi2.median(d)) / d for d in (1, 2, 3)}
