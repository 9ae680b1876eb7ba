"""UWB two-way ranging: the tag's distance to one known anchor at a time.

The Crazyflie's Loco Positioning System in its two-way-ranging mode (TWR): the tag on the
agent ranges the anchors in turn (one per exchange, ~100 exchanges a second in all), each
exchange one distance. The model of a range to anchor ``a`` (world ``x_a``), the tag at
``t_tag`` in the body frame, the body at pose ``(R, p)``::

    r = || p + R t_tag - x_a || + b + n,     n ~ N(0, sigma^2)   (plus NLOS: below)

``b``: the system's range bias (the antennas' delay left after calibration, m), stated in
the map. Non-line-of-sight exchanges (the direct path blocked, the pulse taken on a
reflection) read *long*: the simulator adds ``U(nlos_m)`` to a share
``nlos_probability`` of them; the estimators meet them with a gate (EKF) and a robust
kernel (graphs), not with the Gaussian above.

References: Bitcraze, "Loco Positioning System: TWR mode" (firmware ``lpsTwrTag.c``, the
ranging loop; ``mm_distance.c``, its EKF row); M. W. Mueller, M. Hamer, R. D'Andrea,
"Fusing ultra-wideband range measurements with accelerometers and rate gyroscopes for
quadrocopter state estimation", ICRA 2015, doi:10.1109/ICRA.2015.7139421.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .layouts import Layout
from .records import _set, _time
from .registry import SensorKind, register


@dataclass(frozen=True, eq=False)
class UwbRange:
    """One two-way-ranging exchange: the distance (m) from the tag to ``anchor_id``,
    bias included, with its stated 1-sigma."""

    t_s: float
    anchor_id: int
    range_m: float
    sigma_m: float = 0.1

    def __post_init__(self) -> None:
        _set(self, "t_s", _time(self.t_s))
        r, s = float(self.range_m), float(self.sigma_m)
        if not (math.isfinite(r) and 0.0 <= r <= MAX_RANGE_M):
            raise InputError(f"range_m must be in [0, {MAX_RANGE_M:g}] m, got {self.range_m!r}")
        if not (math.isfinite(s) and s > 0):
            raise InputError(f"sigma_m must be positive and finite, got {self.sigma_m!r}")
        _set(self, "anchor_id", int(self.anchor_id))
        _set(self, "range_m", r)
        _set(self, "sigma_m", s)


MAX_RANGE_M = 300.0  # DW1000 reach, generously


@dataclass(frozen=True)
class UwbSystem:
    """A UWB installation: the anchors (world, m), the ranges' bias (m) and stated 1-sigma
    (m); and, for the simulator, the exchange rate (Hz, all anchors together) and the NLOS
    share and excess range (m). Where the tag sits on the body is its sensor's mounting
    (:class:`lumenpose.sensors.agent.SensorSetup`: ``body_T_sensor``'s ``t_m``)."""

    anchors: Layout
    bias_m: float = 0.0
    sigma_m: float = 0.1
    rate_hz: float = 100.0
    nlos_probability: float = 0.05
    nlos_m: tuple[float, float] = (0.3, 1.0)

    def __post_init__(self) -> None:
        if len(self.anchors) < 1:
            raise InputError("a UWB system needs anchors")
        for name, positive in (("sigma_m", True), ("rate_hz", True), ("bias_m", False),
                               ("nlos_probability", False)):  # fmt: skip
            v = float(getattr(self, name))
            if not (math.isfinite(v) and (v > 0 if positive else v >= 0)):
                raise InputError(f"{name} must be finite and {'>' if positive else '>='} 0, "
                                 f"got {v!r}")  # fmt: skip
        lo, hi = (float(x) for x in self.nlos_m)
        if not (0 <= lo <= hi) or self.nlos_probability > 1:
            raise InputError("nlos_m must be 0 <= lo <= hi, nlos_probability in [0, 1]")
        object.__setattr__(self, "nlos_m", (lo, hi))

    @classmethod
    def loco(cls, center_m=(2.5, 2.5, 0.0), size_m=(4.0, 4.0, 2.5), **kw) -> UwbSystem:
        """The Loco system's usual layout: 8 anchors at the corners of a ``size_m`` room
        (floor and ceiling), its floor centred on ``center_m``; ids 0..7."""
        c, h = np.asarray(center_m, float), 0.5 * np.asarray(size_m, float)
        corners = [(sx, sy, sz) for sz in (0, 1) for sx in (-1, 1) for sy in (-1, 1)]
        pos = np.array([[c[0] + sx * h[0], c[1] + sy * h[1], c[2] + 2 * sz * h[2]]
                        for sx, sy, sz in corners])  # fmt: skip
        return cls(Layout(np.arange(8), pos, np.full(8, np.nan)), **kw)

    def true_range(self, anchor_id: int, tag_m) -> float:
        """The line-of-sight range from a tag at ``tag_m`` (world), no bias, no noise."""
        return float(np.linalg.norm(np.asarray(tag_m, float) - self.anchors.position(anchor_id)))


def simulate_ranges(trajectory, setup, rng: np.random.Generator,
                    duration_s: float) -> list[UwbRange]:  # fmt: skip
    """The tag's exchanges along ``trajectory``, the tag at ``setup.mounting.t_m`` on the
    body: the anchors in turn at ``rate_hz``, each range ``true + bias + N(0, sigma)
    (+ U(nlos_m) with nlos_probability)``."""
    system: UwbSystem = setup.spec
    t_tag = setup.mounting.t_m
    ids = system.anchors.ids
    n = int(math.floor(duration_s * system.rate_hz))
    out = []
    for k in range(1, n + 1):
        t = k / system.rate_hz
        st = trajectory.state(t)
        a = int(ids[(k - 1) % len(ids)])
        tag = st.p_m + st.R @ t_tag
        r = system.true_range(a, tag) + system.bias_m + rng.normal(0, system.sigma_m)
        if rng.random() < system.nlos_probability:
            r += rng.uniform(*system.nlos_m)
        out.append(UwbRange(t, a, max(r, 0.0), system.sigma_m))
    return out


# -- its spec in a configuration: {"anchors": [{id, x, y, z}, ...], "bias_m", "sigma_m", ...}
def system_doc(s: UwbSystem) -> dict:
    return {"anchors": s.anchors.entries(),
            "bias_m": s.bias_m, "sigma_m": s.sigma_m, "rate_hz": s.rate_hz,
            "nlos_probability": s.nlos_probability, "nlos_m": list(s.nlos_m)}  # fmt: skip


def system_from_doc(d) -> UwbSystem:
    if not isinstance(d, dict):
        raise ValueError("a uwb sensor needs its spec: anchors (and bias_m, sigma_m, ...)")
    unknown = set(d) - set(UwbSystem.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown field(s) {', '.join(sorted(unknown))}")
    a = d["anchors"]
    if not isinstance(a, list) or not a:
        raise ValueError("anchors must be a non-empty list of {id, x, y, z}")
    ids = np.array([int(e["id"]) for e in a])
    xyz = np.array([[float(e[k]) for k in "xyz"] for e in a])
    layout = Layout(ids, xyz, np.full(len(a), np.nan))
    kw = {k: v for k, v in d.items() if k != "anchors"}
    if "nlos_m" in kw:
        kw["nlos_m"] = tuple(kw["nlos_m"])
    return UwbSystem(layout, **kw)


def _exact(r: UwbRange, scenario, R, p) -> UwbRange:
    """The exchange's range, line of sight and noise-free (bias included), at body pose
    ``(R, p)``."""
    from dataclasses import replace

    setup = scenario.setup("uwb")
    tag = setup.mounting.sensor_pose(R, p)[1]
    return replace(r, range_m=setup.spec.true_range(r.anchor_id, tag) + setup.spec.bias_m)


# -- the kind: its record on the wire ------------------------------------------------------
_WIRE = struct.Struct("<dIdd")  # t f8 | anchor u4 | range_m f8 | sigma_m f8       28 bytes


def _encode(r: UwbRange) -> bytes:
    return _WIRE.pack(r.t_s, r.anchor_id, r.range_m, r.sigma_m)


def _decode(body: memoryview) -> UwbRange:
    if len(body) != _WIRE.size:
        raise InputError(f"body is {len(body)} bytes, expected {_WIRE.size}")
    return UwbRange(*_WIRE.unpack(body))


register(SensorKind(
    "uwb", UwbRange, 12, _encode, _decode,
    spec_from_doc=system_from_doc, spec_doc=system_doc, simulate=simulate_ranges,
    default_spec=lambda c: UwbSystem.loco(center_m=(float(c[0]), float(c[1]), 0.0)),
    exact=_exact,
    summary="UWB two-way ranging (Loco TWR): the tag's range to one anchor",
))  # fmt: skip
