"""Exceptions of the estimation layer (each a ``lumenpose.sensors.errors.LumenposeError``)."""

from __future__ import annotations

from lumenpose.sensors.errors import InputError, LumenposeError


class DegenerateGeometryError(LumenposeError, ValueError):
    """Too few points, collinear/coincident anchors or an otherwise unobservable pose."""


class NotConvergedError(LumenposeError, RuntimeError):
    """An iterative solver did not converge; the message says how far it got."""


class LateRecordError(LumenposeError, ValueError):
    """A record older than the estimator's history horizon (or its applied window)."""


class DuplicateRecordError(LumenposeError, ValueError):
    """A late record the estimator already holds (the same sensor, time and anchors):
    captured traffic played again would otherwise be fused twice."""


class UnknownAnchorError(LumenposeError, KeyError):
    """A record names an anchor/emitter id that is not in the layout."""


__all__ = [
    "DegenerateGeometryError",
    "InputError",
    "LateRecordError",
    "DuplicateRecordError",
    "LumenposeError",
    "NotConvergedError",
    "UnknownAnchorError",
]
