"""Exception classes shared by every lumenpose package.

Every error a caller can provoke with bad input is a subclass of :class:`LumenposeError`
and of the matching built-in (``ValueError``), so ``except ValueError`` keeps working.
"""

from __future__ import annotations


class LumenposeError(Exception):
    """Base class of every error lumenpose raises on purpose."""


class InputError(LumenposeError, ValueError):
    """An argument has the wrong shape, a non-finite value, or is out of its domain."""


class GeometryError(LumenposeError, ValueError):
    """A sensor model was given an impossible geometry (e.g. a lens axis on its CCD)."""


class LayoutError(LumenposeError, ValueError):
    """An anchor layout (file or array) is malformed; the message names the line."""
