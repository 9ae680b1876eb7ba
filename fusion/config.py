"""One configuration for every estimator: the agent (its IMU and its sensors, each with
its own installation, mounting and clock: :mod:`lumenpose.sensors.agent`), the LED anchor
layout, and the estimators' tuning.

Defaults live here and nowhere else; ``FusionConfig.describe()`` prints them. The files
that set them are read in :mod:`lumenpose.transport.anchors` (``docs/configuration.md``).
"""

from __future__ import annotations

import typing
from dataclasses import dataclass, fields, replace

import numpy as np

from lumenpose.sensors.agent import SensorSetup, check_setups, setup_of
from lumenpose.sensors.errors import InputError
from lumenpose.sensors.imu import IMU_SEMANTICS, ImuSpec
from lumenpose.sensors.layouts import Layout
from lumenpose.sensors.lccd import LinearCcdSensor
from lumenpose.sensors.lighthouse import LighthouseSystem
from lumenpose.sensors.psd import PsdCamera


@dataclass
class FusionConfig:
    layout: Layout  # the LED anchors (CCD, PSD); a Lighthouse agent: its stations' origins
    imu: ImuSpec
    #: the agent's sensors, one per kind, each with its spec, mounting, time offset and
    #: noise scale (:class:`lumenpose.sensors.agent.SensorSetup`); each kind's model reads
    #: its own
    sensors: tuple[SensorSetup, ...] = ()
    station_sigma_m: float = 0.0  # the batch refines each station's pose about its config
    station_sigma_rad: float = 0.0  # ... with these prior sigmas (0, 0: taken as exact)
    #: > 0: the batch refining the stations also refines, per station and sweep, a phase
    #: and a tilt correction of the light plane, with this prior sigma
    sweep_sigma_rad: float = 0.0
    anchor_sigma_m: float = 0.0  # survey uncertainty of each anchor coordinate (1-sigma)
    anchor_sigma_floor_m: float = 1e-6  # graphs: prior sigma of a perfectly known anchor
    #: the EKF refines each anchor's position (3 states each, prior anchor_sigma_m) instead
    #: of widening R by the survey error; O((15 + 3 N)^2) per update: tens of anchors
    estimate_anchors: bool = False
    gate_probability: float = 0.999  # chi-square innovation gate
    history_s: float = 0.5  # late records within this horizon are fused at their own time
    imu_semantics: str = "interval_average"  # or "instantaneous": what a sample means
    gyro_scale_sigma: float = 0.0  # the IMU's scale/misalignment error (relative, 1-sigma)
    accel_scale_sigma: float = 0.0  # as its datasheet gives it after calibration
    imu_gap_s: float = 0.05  # an IMU interval longer than this is a gap
    #: a filtered IMU's lag behind the motion (its low-pass filter's group delay, e.g.
    #: sensors.imu.butterworth2_delay_s), whose error tau du/dt is process noise
    #: (lumenpose.fusion.imu.lag_covariance); 0: the samples do not lag
    imu_lag_gyro_s: float = 0.0
    imu_lag_accel_s: float = 0.0
    gap_accel_sigma_m_s2: float = 2.0  # random-acceleration noise across a gap (walking pace)
    gap_gyro_sigma_rad_s: float = 0.3  # tuned on the walk; a 200 deg/s flight is lost anyway
    init_window_s: float = 0.2  # start-up: records before the first try (lumenpose.fusion.startup)
    init_max_window_s: float = 1.0  # ... the window grows to this while undetermined, then slides
    init_velocity_sigma_m_s: float = 0.3  # the start-up graph's prior on the first velocity
    init_motion_sigma_m: float = 0.03  # ... on the snapshot's position (the agent moved)
    init_motion_sigma_rad: float = 0.03  # ... and attitude
    init_max_sigma_m: float = 0.01  # the start-up state's marginal must be within these:
    init_max_sigma_rad: float = 0.02  # the data, not the prior, determine it
    init_max_sigma_m_s: float = 0.1
    reset_after_rejects: int = 40  # consecutive gate rejects: evidence of divergence ...
    divergence_s: float = 0.5  # ... once the run has lasted this long
    restart_holdoff_s: float = 2.0  # no divergence declared this soon after a (re)start
    #: a sensor's time offset, when it is estimated (SensorSetup.estimate_time_offset):
    time_offset_sigma_s: float = 0.01  # its prior sigma about the stated offset
    time_offset_walk_s_sqrt_s: float = 1e-5  # ... and its random walk
    adapt_noise: bool = True  # the IMU's and each sensor's noise scale follow the innovations
    noise_window: int = 400  # blocks (readings) the noise split is estimated over
    noise_scale_per_anchor: bool = False  # a scale per (sensor, anchor), not per sensor
    noise_scale_max: float = 1e6  # of the variance: a sigma up to 1000x the stated one
    lost_sigma_m: float = 0.1  # prior position sigma at an update above which: re-start
    restart_window_s: float = 0.03  # a restart's first window (the agent may be moving)
    restart_velocity_sigma_m_s: float = 3.0
    restart_motion_sigma_m: float = 0.05
    restart_motion_sigma_rad: float = 0.1
    iterate_above_m: float = 2e-3  # prior position sigma above which updates iterate (IEKF)
    iterations_max: int = 4
    lag_s: float = 1.0
    lag_step_s: float = 0.1  # fixed-lag: the window moves (marginalises) in these steps
    isam2_factorization: str = "QR"  # CHOLESKY met "indeterminate system" on 1 um readings
    isam2_relinearize_skip: int = 10
    isam2_relinearize_threshold: float = 0.1
    isam2_wildfire_threshold: float = (
        1e-9  # GTSAM's 1e-3 (1 mm!) freezes sub-mm updates  # fixed-lag smoother window
    )
    robust_k: float | None = 3.0  # Cauchy kernel scale (whitened) in the graphs; None: Gaussian
    reorder_s: float = 0.05  # fixed-lag: records wait this long to be put in time order
    integration_sigma: float = 1e-5  # GTSAM preintegration integration noise

    def __post_init__(self) -> None:
        if isinstance(self.sensors, dict):
            raise InputError("sensors: a list of SensorSetup (lumenpose.sensors.agent), not a dict")
        self.sensors = check_setups(self.sensors)
        if self.imu_semantics not in IMU_SEMANTICS:
            raise InputError(
                f"imu_semantics must be one of {', '.join(IMU_SEMANTICS)}, "
                f"got {self.imu_semantics!r}"
            )
        for name in ("station_sigma_m", "station_sigma_rad", "sweep_sigma_rad",
                     "imu_lag_gyro_s", "imu_lag_accel_s"):  # fmt: skip
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0.0):
                raise InputError(f"{name} must be finite and >= 0, got {v!r}")
        if self.sweep_sigma_rad > 0 and not self.refines_stations:
            raise InputError("sweep_sigma_rad > 0 needs the stations refined (station_sigma_*)")
        sigma = self.anchor_sigma_m
        if self.estimate_anchors and not (np.isfinite(sigma) and sigma > 0):
            raise InputError(f"estimate_anchors needs anchor_sigma_m > 0 (a prior), got {sigma!r}")
        if self.estimate_anchors and self.ccd_sensor is None and self.psd_camera is None:
            raise InputError("estimate_anchors: no CCD or PSD sensor has anchors to refine")

    @classmethod
    def from_scenario(cls, scenario, **overrides) -> FusionConfig:
        """The configuration matching a simulated :class:`lumenpose.sensors.scenario.Scenario`:
        its sensors as installed (:attr:`~lumenpose.sensors.scenario.Scenario.setups`), its
        IMU's errors unstated but a low-pass filter's lag, which a firmware states."""
        c = scenario.config
        e = c.imu_errors
        kwargs = {
            "layout": scenario.layout,
            "imu": c.imu,
            "sensors": scenario.setups,
            "imu_semantics": c.imu_semantics,
        }
        if e is not None:
            kwargs["imu_lag_gyro_s"], kwargs["imu_lag_accel_s"] = e.lag_s
        return cls(**{**kwargs, **overrides})

    # -- the agent's sensors ---------------------------------------------------------------
    def sensor(self, kind: str) -> SensorSetup | None:
        """The agent's ``kind`` sensor, or None."""
        return setup_of(self.sensors, kind)

    def require(self, kind: str) -> SensorSetup:
        """The agent's ``kind`` sensor; :class:`InputError` if it has none."""
        s = setup_of(self.sensors, kind)
        if s is None:
            raise InputError(f"no {kind} sensor is configured (sensors: {', '.join(self.kinds)})")
        return s

    def spec(self, kind: str):
        """The spec of the agent's ``kind`` sensor, or None."""
        s = setup_of(self.sensors, kind)
        return None if s is None else s.spec

    def with_sensor(self, kind: str, **changes) -> FusionConfig:
        """This configuration with the ``kind`` sensor's fields changed (``InputError`` if
        the agent has none)."""
        if self.sensor(kind) is None:
            raise InputError(f"no {kind} sensor to change (sensors: {self.kinds})")
        setups = tuple(replace(s, **changes) if s.kind == kind else s for s in self.sensors)
        return replace(self, sensors=setups)

    def with_mountings(self, mountings: dict) -> FusionConfig:
        """This configuration with the sensors of ``mountings`` (kind to ``Mounting``, as
        :attr:`~lumenpose.fusion.ekf.EkfEstimator.mountings` estimates them) mounted there."""
        config = self
        for kind, mounting in mountings.items():
            config = config.with_sensor(kind, mounting=mounting)
        return config

    @property
    def kinds(self) -> tuple[str, ...]:
        return tuple(s.kind for s in self.sensors)

    @property
    def ccd_sensor(self) -> LinearCcdSensor | None:
        return self.spec("ccd")

    @property
    def psd_camera(self) -> PsdCamera | None:
        return self.spec("psd")

    @property
    def lighthouse(self) -> LighthouseSystem | None:
        """The base stations and the deck's photodiodes (a Lighthouse agent)."""
        return self.spec("lighthouse")

    @property
    def offset_estimated(self) -> SensorSetup | None:
        """The sensor whose time offset the EKF estimates, or None."""
        return next((s for s in self.sensors if s.estimate_time_offset), None)

    def require_ccd(self) -> LinearCcdSensor:
        """The CCD sensor, or :class:`InputError` if this configuration has none."""
        if self.ccd_sensor is None:
            raise InputError("a CCD detection, but no ccd sensor is configured")
        return self.ccd_sensor

    def require_psd(self) -> PsdCamera:
        """The PSD camera, or :class:`InputError` if this configuration has none."""
        if self.psd_camera is None:
            raise InputError("a PSD observation, but no psd sensor is configured")
        return self.psd_camera

    @property
    def refines_stations(self) -> bool:
        """The batch refines the Lighthouse stations (a station sigma above zero)."""
        return max(self.station_sigma_m, self.station_sigma_rad) > 0.0

    def with_stations_fixed(self) -> FusionConfig:
        """This configuration with the Lighthouse stations taken as exact: refining them
        takes the whole flight (the batch); the start-up and the fixed-lag graphs do not."""
        return replace(self, station_sigma_m=0.0, station_sigma_rad=0.0, sweep_sigma_rad=0.0)

    def describe(self) -> str:
        skip = {"layout", "sensors"}
        lines = [
            f"{f.name} = {getattr(self, f.name)!r}" for f in fields(self) if f.name not in skip
        ]
        lines.append(f"layout: {len(self.layout)} anchors")
        lines += [
            f"sensors[{i}]: {s.kind} ({type(s.spec).__name__}), t_m {s.mounting.t_m.tolist()}, "
            f"time offset {s.time_offset_s:g} s{' (estimated)' if s.estimate_time_offset else ''}, "
            f"noise scale {s.noise_scale:g}"
            for i, s in enumerate(self.sensors)
        ]
        return "\n".join(lines)

    def tuning(self) -> dict:
        """The estimators' tuning: every field but the agent's description (what a
        configuration file's ``[tuning]`` table sets)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name in TUNING}


#: the fields a ``[tuning]`` table may set: all but the agent's description
TUNING = tuple(
    f.name for f in fields(FusionConfig)
    if f.name not in ("layout", "imu", "sensors", "imu_semantics", "imu_lag_gyro_s",
                      "imu_lag_accel_s")
)  # fmt: skip

#: each tuning field's type (``typing.get_type_hints``: the annotations are strings)
_TUNING_TYPES = {k: v for k, v in typing.get_type_hints(FusionConfig).items() if k in TUNING}


def check_tuning(table) -> dict:
    """A table of tuning fields (a ``[tuning]`` table, a map's ``tuning``), each value of
    its field's type (a number for a float field, an integer for an int one, true/false
    for a bool one, a string for a name), floats as floats; ``InputError`` naming the
    field (``tuning.<field>``) otherwise."""
    if not isinstance(table, dict):
        raise InputError("tuning must be a table of tuning fields")
    out = {}
    for k, v in table.items():
        if k not in _TUNING_TYPES:
            raise InputError(f"tuning.{k}: not a tuning field")
        want = _TUNING_TYPES[k]
        ok = {
            bool: isinstance(v, bool),
            int: isinstance(v, int) and not isinstance(v, bool),
            str: isinstance(v, str),
        }.get(want, isinstance(v, int | float) and not isinstance(v, bool))
        if not ok:
            name = {bool: "true or false", int: "an integer", str: "a string"}.get(want, "a number")
            raise InputError(f"tuning.{k} = {v!r}: must be {name}")
        out[k] = float(v) if want not in (bool, int, str) else v
    return out
