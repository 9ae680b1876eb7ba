"""Exceptions of the estimation layer (each a ``lumenpose.sensors.errors.LumenposeError``)."""

from __future__ import annotations

from lumenpose.sensors.errors import InputError, LumenposeError


class DegenerateGeometryError(LumenposeError, ValueError):
    """Too few points, collinear/coincident anchors or an otherwise unobservable pose."""


class NotConvergedError(LumenposeError, RuntimeError):
    """An iterative solver did not converge; the message says how far it got."""


__all__ = ["DegenerateGeometryError", "InputError", "LumenposeError", "NotConvergedError"]
