"""lumenpose sensor physics and simulation (numpy/scipy only; no estimation, no zenoh).

- :mod:`lumenpose.sensors.lccd`: the linear-CCD position-orientation sensor (seed 000).
- :mod:`lumenpose.sensors.psd`: the PSD angle-of-arrival receiver (seed 001).
- :mod:`lumenpose.sensors.layouts`: the papers' anchors and layout files.
- :mod:`lumenpose.sensors.frames`: rotations, the CCD paper's Euler convention.
"""

from .errors import GeometryError, InputError, LayoutError, LumenposeError

__all__ = ["GeometryError", "InputError", "LayoutError", "LumenposeError"]
