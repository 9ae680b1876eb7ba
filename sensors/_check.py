"""Argument checks raising :class:`~lumenpose.sensors.errors.InputError` that name the argument."""

from __future__ import annotations

import numpy as np

from .errors import InputError


def as_points(x, name: str, dim: int = 3) -> np.ndarray:
    """Return ``x`` as a finite float array of shape (N, dim); a single point becomes (1, dim)."""
    a = np.asarray(x, dtype=float)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != dim:
        raise InputError(f"{name} must have shape (N, {dim}) or ({dim},), got {np.shape(x)}")
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise InputError(f"{name} has a non-finite value at row {bad[0]}, column {bad[1]}")
    return a


def as_rotation(R, name: str = "R", tol: float = 1e-6) -> np.ndarray:
    """Return ``R`` as a 3x3 rotation matrix; raise unless orthonormal with det +1."""
    a = np.asarray(R, dtype=float)
    if a.shape != (3, 3):
        raise InputError(f"{name} must be 3x3, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} has non-finite entries")
    if np.abs(a.T @ a - np.eye(3)).max() > tol or np.linalg.det(a) < 0:
        raise InputError(f"{name} is not a rotation matrix (R^T R != I or det < 0)")
    return a


def finite_scalar(x, name: str) -> float:
    v = float(x)
    if not np.isfinite(v):
        raise InputError(f"{name} must be finite, got {x!r}")
    return v


def doc_vector(v, n: int, what: str, limit: float) -> np.ndarray:
    """A document's list of ``n`` numbers (not booleans), finite and within ``limit``;
    ``ValueError`` naming ``what`` otherwise."""
    if (
        not isinstance(v, list)
        or len(v) != n
        or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v)
    ):
        raise ValueError(f"{what} must be a list of {n} numbers, got {v!r}")
    a = np.array(v, dtype=float)
    if not (np.isfinite(a).all() and np.abs(a).max() <= limit):
        raise ValueError(f"{what} must be finite and within {limit:g}, got {v!r}")
    return a
