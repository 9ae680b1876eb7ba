"""The EKF's error state as named blocks: which states there are, and where each one lives.

The navigation and bias blocks come first, in GTSAM's tangent order (so that the first 15
states are comparable with a ``CombinedImuFactor`` graph's marginals):

    attitude (3)    dtheta, body frame: R <- R Exp(dtheta)
    position (3)    dp, body frame (``Pose3``'s retract)
    velocity (3)    dv, world frame
    accel_bias (3), gyro_bias (3)   ``ConstantBias`` order

then the blocks a configuration asks for, each after the ones before it:
``time_offset`` (1, s: the optical-IMU ``t_d``), ``("mounting", kind)`` (6: a sensor's
``body_T_sensor``, ``[dtheta, dt]`` on the right, sensor frame), ``("station", id)`` (6: a
Lighthouse station's ``[dtheta, do]``), ``("anchor", id)`` (3: an anchor's world position,
m).

Everything that indexes the state vector asks the layout (:meth:`StateLayout.cols`,
:meth:`StateLayout.slice`); no column number is written anywhere else.
"""

from __future__ import annotations

import builtins
from collections.abc import Hashable, Iterable

import numpy as np

#: the blocks every filter has, with their sizes
CORE = (("attitude", 3), ("position", 3), ("velocity", 3), ("accel_bias", 3), ("gyro_bias", 3))
POSE = ("attitude", "position")  # what an optical reading measures


class StateLayout:
    """Named blocks, each a contiguous slice of the error state, in the order given."""

    def __init__(self, blocks: Iterable[tuple[Hashable, int]]):
        self._slices: dict[Hashable, builtins.slice] = {}
        n = 0
        for name, size in blocks:
            if name in self._slices:
                raise ValueError(f"state block {name!r} twice")
            if size <= 0:
                raise ValueError(f"state block {name!r}: size {size} must be positive")
            self._slices[name] = slice(n, n + size)
            n += size
        self.n = n

    @classmethod
    def for_filter(
        cls, time_offset: bool = False, stations: Iterable = (), anchors: Iterable = (),
        mountings: Iterable = (),
    ) -> StateLayout:  # fmt: skip
        """The core blocks, then a time offset, each estimated mounting's (by sensor kind),
        each station's and each anchor's, in the order given (sorted ids make one layout
        per configuration)."""
        blocks: list[tuple[Hashable, int]] = list(CORE)
        if time_offset:
            blocks.append(("time_offset", 1))
        blocks += [(("mounting", k), 6) for k in mountings]
        blocks += [(("station", s), 6) for s in stations]
        blocks += [(("anchor", a), 3) for a in anchors]
        return cls(blocks)

    def __contains__(self, name: Hashable) -> bool:
        return name in self._slices

    def slice(self, name: Hashable) -> builtins.slice:
        """The block's slice of the error state (``KeyError`` naming it if absent)."""
        try:
            return self._slices[name]
        except KeyError:
            raise KeyError(f"no state block {name!r} in {list(self._slices)}") from None

    def cols(self, *names: Hashable) -> np.ndarray:
        """The blocks' columns, in the order named (int array)."""
        return np.concatenate([np.arange(self.slice(n).start, self.slice(n).stop) for n in names])

    def blocks(self, kind: str) -> list[Hashable]:
        """The ids of the blocks named ``(kind, id)``, in layout order (e.g. "station")."""
        return [k[1] for k in self._slices if isinstance(k, tuple) and k[0] == kind]

    @property
    def nav(self) -> builtins.slice:
        """The attitude, position and velocity blocks together."""
        return slice(self._slices["attitude"].start, self._slices["velocity"].stop)

    @property
    def bias(self) -> builtins.slice:
        """The accelerometer and gyro bias blocks together."""
        return slice(self._slices["accel_bias"].start, self._slices["gyro_bias"].stop)

    @property
    def n_core(self) -> int:
        """The size of the navigation and bias blocks (15): the IMU moves these alone."""
        return self._slices["gyro_bias"].stop
