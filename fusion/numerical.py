"""Central-difference Jacobians: the one helper every analytic Jacobian is checked against.

Like GTSAM's ``python/gtsam/utils/numerical_derivative.py``: ``numerical_jacobian`` for
functions of vectors, ``numerical_pose_jacobian`` for functions of a pose perturbed as
``R Exp(omega)``, ``t + R v`` (GTSAM's ``[omega, v]`` order).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from lumenpose.sensors.frames import so3_exp


def numerical_jacobian(f: Callable[[np.ndarray], np.ndarray], x, h: float = 1e-6) -> np.ndarray:
    """d f / d x by central differences; ``f`` returns an array, ``x`` is a vector."""
    x = np.asarray(x, dtype=float)
    f0 = np.asarray(f(x), dtype=float)
    J = np.empty(f0.shape + x.shape)
    for i in range(x.size):
        e = np.zeros_like(x)
        e.flat[i] = h
        J[..., i] = (np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h)
    return J


def numerical_pose_jacobian(
    f: Callable[[np.ndarray, np.ndarray], np.ndarray], R, t, h: float = 1e-6
) -> np.ndarray:
    """d f(R, t) / d [omega, v] for the right perturbation ``(R Exp(omega), t + R v)``."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)

    def g(xi: np.ndarray) -> np.ndarray:
        return f(R @ so3_exp(xi[:3]), t + R @ xi[3:])

    return numerical_jacobian(g, np.zeros(6), h)
