"""Seeded scenarios: a trajectory, an IMU, an LED schedule -> time-ordered records + truth.

The simulator never imports the estimator. A scenario's ``records`` are sorted by
``t_s``; ground truth is the trajectory itself plus the IMU's true biases.

LED schedules (one place for both sensors):
- CCD: anchors flash **one at a time** in slots of ``slot_s`` (order configurable); a slot
  yields a :class:`~lumenpose.sensors.records.CcdDetection` only if its anchor is read by at
  least one unit (up to four readings, NaN elsewhere), taken at the slot's middle.
- PSD: per FDMA window of ``window_s``, all emitters in view at once (``mode="fdma"``) or
  one emitter per window in turn (``mode="sequential"``). Impact noise is ``sigma_10ms_m``
  at 10 ms and the reference distance, scaled by sqrt(10 ms / window) and by
  (distance / 2.478 m)^2 (seed 001 Sec. 5.2: precision falls with the square of distance).
- Lighthouse: each base station's rotor turns at its channel's rate; every turn each of
  its two planes sweeps the deck at the instant :func:`~.lighthouse.crossing_phase_rad`
  gives, and yields one :class:`~lumenpose.sensors.records.LighthouseSweep` of the
  photodiodes that see the station, unless the turn is occluded (``occlusion``, a share).

Model mismatch (all zero by default; the estimators' model has none of it): readings whose
true noise is ``true_sigma_factor`` times the stated one; anchors whose true positions are
off the published layout by ``anchor_error_m`` (1-sigma per coordinate); optical time
stamps ``clock_offset_s`` later than the instant they were taken; readings taken from a
pose perturbed by ``pose_jitter_m`` / ``pose_jitter_rad`` (white, 1-sigma per axis), as
when readings are synthesised from a motion-capture truth; IMU errors
(:class:`~lumenpose.sensors.imu.ImuErrors`) and sample semantics.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from . import registry
from .agent import Mounting, SensorSetup, setup_of
from .frames import so3_exp, transform_to
from .imu import INTERVAL_AVERAGE, ImuErrors, ImuSeries, ImuSpec, synthesize_imu
from .layouts import Layout, ccd_paper_layout, psd_paper_layout
from .lccd import LinearCcdSensor
from .lighthouse import LighthouseSystem, crossing_phase_rad, rotor_hz, sweep_angle
from .psd import PsdCamera
from .records import CcdDetection, ImuSample, LighthouseSweep, PsdObservation, Record, time_order
from .trajectory import Trajectory, aggressive_flight, figure_eight, hover

PSD_REFERENCE_DISTANCE_M = 2.478


@dataclass(frozen=True)
class CcdSchedule:
    slot_s: float = 2.5e-3
    order: tuple[int, ...] | None = None  # anchor ids; None: all, by id
    sigma_m: float = 1e-6  # reading noise, 1-sigma, as stated in each detection
    dead_units: tuple[int, ...] = ()  # 0-based units that never read
    true_sigma_factor: float = 1.0  # the readings' true noise / the stated sigma_m
    #: ``(anchor id, factor)``: anchors whose readings are this much noisier still (a
    #: dim or far LED, a reflection)
    noisy_anchors: tuple[tuple[int, float], ...] = ()


@dataclass(frozen=True)
class PsdSchedule:
    window_s: float = 0.01
    mode: str = "fdma"  # or "sequential"
    sigma_10ms_m: float = 6.9e-6
    true_sigma_factor: float = 1.0  # the impacts' true noise / the stated covariance


@dataclass(frozen=True)
class LighthouseSchedule:
    sigma_rad: float = 1e-4  # sweep-angle noise, 1-sigma, as stated in each sweep
    occlusion: float = 0.02  # the share of a station's sweeps lost (a blade, a hand)
    true_sigma_factor: float = 1.0  # the angles' true noise / the stated sigma_rad
    #: the stations (None: LighthouseSystem.two_stations about the trajectory's start)
    system: LighthouseSystem | None = None


@dataclass(frozen=True)
class ScenarioConfig:
    trajectory: Trajectory
    sensor: str  # "ccd", "psd" or "lighthouse"
    duration_s: float = 60.0
    imu: ImuSpec = field(default_factory=ImuSpec.bmi088)
    imu_rate_hz: float = 1000.0
    imu_semantics: str = INTERVAL_AVERAGE  # or "instantaneous"
    imu_errors: ImuErrors | None = None
    ccd: CcdSchedule = field(default_factory=CcdSchedule)
    psd: PsdSchedule = field(default_factory=PsdSchedule)
    lighthouse: LighthouseSchedule = field(default_factory=LighthouseSchedule)
    layout: Layout | None = None
    body_R_sensor: np.ndarray = field(default_factory=lambda: np.eye(3))
    body_t_sensor_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    anchor_error_m: float = 0.0  # true anchors off the published layout (1-sigma per axis)
    clock_offset_s: float = 0.0  # optical stamps later than the measurement by this
    pose_jitter_m: float = 0.0  # readings taken at a perturbed pose (1-sigma per axis)
    pose_jitter_rad: float = 0.0
    #: the agent's other sensors (lumenpose.sensors.agent.SensorSetup: a UWB tag), each
    #: simulated by its kind's hook (lumenpose.sensors.registry.simulate) at its mounting
    sensors: tuple = ()
    name: str = "custom"


@dataclass
class Scenario:
    config: ScenarioConfig
    records: list[Record]
    imu: ImuSeries
    layout: Layout  # as published: what an estimator is given
    ccd_sensor: LinearCcdSensor | None
    psd_camera: PsdCamera | None
    true_layout: Layout | None = None  # where the anchors are (None: as published)
    lighthouse: LighthouseSystem | None = None  # the base stations (a Lighthouse agent)

    @property
    def trajectory(self) -> Trajectory:
        return self.config.trajectory

    @property
    def setups(self) -> tuple[SensorSetup, ...]:
        """The agent's sensors as installed: the main one (its spec, ``body_T_sensor``) and
        the others (``ScenarioConfig.sensors``)."""
        c = self.config
        spec = {"ccd": self.ccd_sensor, "psd": self.psd_camera, "lighthouse": self.lighthouse}
        main = SensorSetup(c.sensor, spec[c.sensor], Mounting(c.body_R_sensor, c.body_t_sensor_m))
        return (main, *c.sensors)

    def setup(self, kind: str) -> SensorSetup:
        """The agent's ``kind`` sensor (``KeyError`` if it has none)."""
        s = setup_of(self.setups, kind)
        if s is None:
            raise KeyError(f"the scenario's agent has no {kind} sensor")
        return s

    def optical_records(self) -> list[Record]:
        return [r for r in self.records if not isinstance(r, ImuSample)]

    def truth_at(self, t_s: float):
        """``(R, p, v, gyro_bias, accel_bias)`` of the body at ``t_s``."""
        s = self.trajectory.state(t_s)
        k = int(np.clip(np.searchsorted(self.imu.t_s, t_s), 0, len(self.imu.t_s) - 1))
        return s.R, s.p_m, s.v_m_s, self.imu.gyro_bias[k], self.imu.accel_bias[k]


def sensor_pose(config: ScenarioConfig, t_s: float, rng=None) -> tuple[np.ndarray, np.ndarray]:
    """world_T_sensor = world_T_body * body_T_sensor at ``t_s``; with ``rng``, the body pose
    perturbed by the configured pose jitter."""
    R, p = config.trajectory.pose(t_s)
    if rng is not None and (config.pose_jitter_m > 0 or config.pose_jitter_rad > 0):
        R = R @ so3_exp(rng.normal(0.0, config.pose_jitter_rad, 3))
        p = p + rng.normal(0.0, config.pose_jitter_m, 3)
    return R @ config.body_R_sensor, p + R @ config.body_t_sensor_m


def _mismatch_rng(rng: np.random.Generator) -> np.random.Generator:
    """The model mismatch's own stream: spawning leaves ``rng``'s draws as they were."""
    return rng.spawn(1)[0]


def _true_layout(config: ScenarioConfig, layout: Layout, rng) -> Layout:
    if config.anchor_error_m <= 0:
        return layout
    off = rng.normal(0.0, config.anchor_error_m, layout.positions_m.shape)
    return Layout(layout.ids, layout.positions_m + off, layout.freqs_hz)


def ccd_detections(
    config: ScenarioConfig,
    sensor: LinearCcdSensor,
    layout: Layout,
    rng: np.random.Generator,
    mrng: np.random.Generator | None = None,
) -> list[CcdDetection]:
    """``layout``: where the anchors truly are; ``mrng``: the mismatch's stream (pose jitter)."""
    sch = config.ccd
    order = list(layout.ids) if sch.order is None else list(sch.order)
    noisier = dict(sch.noisy_anchors)
    out = []
    n_slots = int(config.duration_s / sch.slot_s)
    for k in range(n_slots):
        t = (k + 0.5) * sch.slot_s
        aid = order[k % len(order)]
        R, p = sensor_pose(config, t, mrng)
        r, valid = sensor.project(transform_to(R, p, layout.position(aid)[None]))
        r, valid = r[0], valid[0]
        valid[list(sch.dead_units)] = False
        if not valid.any():
            continue
        true_sigma = sch.sigma_m * sch.true_sigma_factor * noisier.get(aid, 1.0)
        noisy = r + rng.normal(0.0, true_sigma, r.shape)
        noisy = np.array(
            [u.quantise(np.array([x]))[0] for u, x in zip(sensor.units, noisy, strict=True)]
        )
        t_stamp = t + config.clock_offset_s
        out.append(CcdDetection(t_stamp, aid, np.where(valid, noisy, np.nan), sch.sigma_m))
    return out


def psd_observations(
    config: ScenarioConfig,
    camera: PsdCamera,
    layout: Layout,
    rng: np.random.Generator,
    mrng: np.random.Generator | None = None,
) -> list[PsdObservation]:
    sch = config.psd
    if sch.mode not in ("fdma", "sequential"):
        raise ValueError(f"PSD schedule mode must be 'fdma' or 'sequential', got {sch.mode!r}")
    out = []
    n = int(config.duration_s / sch.window_s)
    for k in range(n):
        t = (k + 0.5) * sch.window_s
        R, p = sensor_pose(config, t, mrng)
        pts = transform_to(R, p, layout.positions_m)
        seen = camera.in_view(pts)
        if sch.mode == "sequential":
            only = k % len(layout)
            seen = seen & (np.arange(len(layout)) == only)
        if not seen.any():
            continue
        d = np.linalg.norm(pts[seen], axis=1)
        sigma = (
            sch.sigma_10ms_m * np.sqrt(0.01 / sch.window_s) * (d / PSD_REFERENCE_DISTANCE_M) ** 2
        )
        true_sigma = sigma * sch.true_sigma_factor
        m = camera.project(pts[seen]) + true_sigma[:, None] * rng.normal(size=(len(d), 2))
        cov = (sigma**2)[:, None, None] * np.eye(2)[None]
        out.append(PsdObservation(t + config.clock_offset_s, layout.ids[seen], m, cov))
    return out


def lighthouse_sweeps(
    config: ScenarioConfig,
    system: LighthouseSystem,
    rng: np.random.Generator,
    mrng: np.random.Generator | None = None,
) -> list[LighthouseSweep]:
    """Each station's sweeps (module docstring): station ``bs`` on channel ``bs + 1``, its
    rotor's phase at t = 0 drawn from ``rng``; each sweep stamped when its plane crossed the
    deck's origin (found by two fixed-point steps from the rotor's phase), its angles those
    of the pose at that instant (perturbed by ``mrng``'s pose jitter)."""
    sch = config.lighthouse
    out = []
    for bs in sorted(system.stations):
        st, f = system.stations[bs], rotor_hz(bs)
        t0 = float(rng.uniform(0.0, 1.0 / f))
        for k in range(int(config.duration_s * f) + 1):
            for w in (0, 1):
                t, alpha = np.nan, 0.0
                for _ in range(2):  # the plane's crossing of the deck: t(alpha(t))
                    t = t0 + (k + float(crossing_phase_rad(alpha, w)) / (2 * np.pi)) / f
                    alpha = float(sweep_angle_at(config, st, t, w))
                    if not np.isfinite(alpha):
                        break
                if not (np.isfinite(alpha) and 0.0 <= t < config.duration_s):
                    continue
                R, p = sensor_pose(config, t, mrng)
                seen = np.flatnonzero(system.visible(bs, R, p))
                if not len(seen) or rng.random() < sch.occlusion:
                    continue
                sweeps = np.full(len(seen), w)
                ang = system.angles(bs, R, p, seen, sweeps)
                ang = ang + rng.normal(0.0, sch.sigma_rad * sch.true_sigma_factor, len(seen))
                out.append(LighthouseSweep(t + config.clock_offset_s, bs, seen, sweeps, ang,
                                           sch.sigma_rad))  # fmt: skip
    return out


def sweep_angle_at(config: ScenarioConfig, station, t_s: float, sweep: int) -> float:
    """The angle of the deck's origin in ``sweep`` of ``station`` at ``t_s``."""
    _, p = sensor_pose(config, t_s)
    return float(sweep_angle(station.in_station(p), sweep))


def simulate(config: ScenarioConfig, seed: int = 0) -> Scenario:
    """Run the simulator: IMU + optical records, merged and sorted by time."""
    rng = np.random.default_rng(seed)
    imu = synthesize_imu(
        config.trajectory,
        config.imu,
        config.imu_rate_hz,
        config.duration_s,
        rng,
        semantics=config.imu_semantics,
        errors=config.imu_errors,
    )
    mrng = _mismatch_rng(rng)
    sensor, camera, system = None, None, None
    optical: list[Record]
    if config.sensor == "ccd":
        layout = config.layout or ccd_paper_layout()
        true = _true_layout(config, layout, mrng)
        sensor = LinearCcdSensor.paper()
        optical = list(ccd_detections(config, sensor, true, rng, mrng))
    elif config.sensor == "psd":
        layout = config.layout or psd_paper_layout()
        true = _true_layout(config, layout, mrng)
        camera = PsdCamera.paper()
        optical = list(psd_observations(config, camera, true, rng, mrng))
    elif config.sensor == "lighthouse":
        start = config.trajectory.pose(0.0)[1]
        system = config.lighthouse.system or LighthouseSystem.two_stations(start)
        layout = true = system.layout()
        optical = list(lighthouse_sweeps(config, system, rng, mrng))
    else:
        raise ValueError(f"sensor must be 'ccd', 'psd' or 'lighthouse', got {config.sensor!r}")
    if config.sensors:  # a stream of their own: the main sensor's draws stay as they were
        other = np.random.default_rng([seed, 1])
        optical += registry.simulate(config.sensors, config.trajectory, other, config.duration_s)
    records: list[Record] = sorted([*imu.samples, *optical], key=time_order)
    return Scenario(config, records, imu, layout, sensor, camera, true, system)


# -- presets ---------------------------------------------------------------------------------
CCD_CENTER_M = (2.5, 2.5, 1.0)  # seed 000's room, 2 m below the anchors
PSD_CENTER_M = (3.73, 4.87, 2.274 - 2.0)  # under seed 001's emitters, 2 m below
LIGHTHOUSE_CENTER_M = (0.0, 0.0, 1.0)  # a two-station room, the stations 1.6 m above
_CENTERS = {"ccd": CCD_CENTER_M, "psd": PSD_CENTER_M, "lighthouse": LIGHTHOUSE_CENTER_M}
#: the sensors a scenario can carry as its main one (others: ScenarioConfig.sensors)
MAIN_SENSORS = tuple(_CENTERS)


def preset(name: str, sensor: str = "ccd", duration_s: float = 60.0, **overrides) -> ScenarioConfig:
    """``hover``, ``walk`` (figure-eight at 0.5 m/s) or ``flight`` (2 m/s, 200 deg/s)."""
    if sensor not in _CENTERS:
        raise ValueError(f"sensor must be one of {', '.join(_CENTERS)}, got {sensor!r}")
    c = _CENTERS[sensor]
    s = 0.45 if sensor == "psd" else 1.0  # the PSD emitters cover a smaller area
    if name == "hover":
        traj = hover(c, duration_s)
    elif name == "walk":
        traj = figure_eight(c, 0.5, (1.0 * s, 0.6 * s), duration_s)
    elif name == "flight":
        traj = aggressive_flight(c, (1.5 * s, 1.0 * s), duration_s)
    else:
        raise ValueError(f"unknown preset {name!r} (hover, walk, flight)")
    cfg = ScenarioConfig(traj, sensor, duration_s, name=f"{name}-{sensor}")
    return replace(cfg, **overrides)
