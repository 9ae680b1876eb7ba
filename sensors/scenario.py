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
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .frames import transform_to
from .imu import ImuSeries, ImuSpec, synthesize_imu
from .layouts import Layout, ccd_paper_layout, psd_paper_layout
from .lccd import LinearCcdSensor
from .psd import PsdCamera
from .records import CcdDetection, ImuSample, PsdObservation, Record, time_order
from .trajectory import Trajectory, aggressive_flight, figure_eight, hover

PSD_REFERENCE_DISTANCE_M = 2.478


@dataclass(frozen=True)
class CcdSchedule:
    slot_s: float = 2.5e-3
    order: tuple[int, ...] | None = None  # anchor ids; None: all, by id
    sigma_m: float = 1e-6  # reading noise, 1-sigma
    dead_units: tuple[int, ...] = ()  # 0-based units that never read


@dataclass(frozen=True)
class PsdSchedule:
    window_s: float = 0.01
    mode: str = "fdma"  # or "sequential"
    sigma_10ms_m: float = 6.9e-6


@dataclass(frozen=True)
class ScenarioConfig:
    trajectory: Trajectory
    sensor: str  # "ccd" or "psd"
    duration_s: float = 60.0
    imu: ImuSpec = field(default_factory=ImuSpec.bmi088)
    imu_rate_hz: float = 1000.0
    ccd: CcdSchedule = field(default_factory=CcdSchedule)
    psd: PsdSchedule = field(default_factory=PsdSchedule)
    layout: Layout | None = None
    body_R_sensor: np.ndarray = field(default_factory=lambda: np.eye(3))
    body_t_sensor_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    name: str = "custom"


@dataclass
class Scenario:
    config: ScenarioConfig
    records: list[Record]
    imu: ImuSeries
    layout: Layout
    ccd_sensor: LinearCcdSensor | None
    psd_camera: PsdCamera | None

    @property
    def trajectory(self) -> Trajectory:
        return self.config.trajectory

    def optical_records(self) -> list[Record]:
        return [r for r in self.records if not isinstance(r, ImuSample)]

    def truth_at(self, t_s: float):
        """``(R, p, v, gyro_bias, accel_bias)`` of the body at ``t_s``."""
        s = self.trajectory.state(t_s)
        k = int(np.clip(np.searchsorted(self.imu.t_s, t_s), 0, len(self.imu.t_s) - 1))
        return s.R, s.p_m, s.v_m_s, self.imu.gyro_bias[k], self.imu.accel_bias[k]


def sensor_pose(config: ScenarioConfig, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """world_T_sensor = world_T_body * body_T_sensor at ``t_s``."""
    R, p = config.trajectory.pose(t_s)
    return R @ config.body_R_sensor, p + R @ config.body_t_sensor_m


def ccd_detections(
    config: ScenarioConfig, sensor: LinearCcdSensor, layout: Layout, rng: np.random.Generator
) -> list[CcdDetection]:
    sch = config.ccd
    order = list(layout.ids) if sch.order is None else list(sch.order)
    out = []
    n_slots = int(config.duration_s / sch.slot_s)
    for k in range(n_slots):
        t = (k + 0.5) * sch.slot_s
        aid = order[k % len(order)]
        R, p = sensor_pose(config, t)
        r, valid = sensor.project(transform_to(R, p, layout.position(aid)[None]))
        r, valid = r[0], valid[0]
        valid[list(sch.dead_units)] = False
        if not valid.any():
            continue
        noisy = r + rng.normal(0.0, sch.sigma_m, r.shape)
        noisy = np.array(
            [u.quantise(np.array([x]))[0] for u, x in zip(sensor.units, noisy, strict=True)]
        )
        out.append(CcdDetection(t, aid, np.where(valid, noisy, np.nan), sch.sigma_m))
    return out


def psd_observations(
    config: ScenarioConfig, camera: PsdCamera, layout: Layout, rng: np.random.Generator
) -> list[PsdObservation]:
    sch = config.psd
    if sch.mode not in ("fdma", "sequential"):
        raise ValueError(f"PSD schedule mode must be 'fdma' or 'sequential', got {sch.mode!r}")
    out = []
    n = int(config.duration_s / sch.window_s)
    for k in range(n):
        t = (k + 0.5) * sch.window_s
        R, p = sensor_pose(config, t)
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
        m = camera.project(pts[seen]) + sigma[:, None] * rng.normal(size=(len(d), 2))
        cov = (sigma**2)[:, None, None] * np.eye(2)[None]
        out.append(PsdObservation(t, layout.ids[seen], m, cov))
    return out


def simulate(config: ScenarioConfig, seed: int = 0) -> Scenario:
    """Run the simulator: IMU + optical records, merged and sorted by time."""
    rng = np.random.default_rng(seed)
    imu = synthesize_imu(config.trajectory, config.imu, config.imu_rate_hz, config.duration_s, rng)
    if config.sensor == "ccd":
        layout = config.layout or ccd_paper_layout()
        sensor, camera = LinearCcdSensor.paper(), None
        optical: list[CcdDetection] | list[PsdObservation] = ccd_detections(
            config, sensor, layout, rng
        )
    elif config.sensor == "psd":
        layout = config.layout or psd_paper_layout()
        sensor, camera = None, PsdCamera.paper()
        optical = psd_observations(config, camera, layout, rng)
    else:
        raise ValueError(f"sensor must be 'ccd' or 'psd', got {config.sensor!r}")
    records: list[Record] = sorted([*imu.samples, *optical], key=time_order)
    return Scenario(config, records, imu, layout, sensor, camera)


# -- presets ---------------------------------------------------------------------------------
CCD_CENTER_M = (2.5, 2.5, 1.0)  # seed 000's room, 2 m below the anchors
PSD_CENTER_M = (3.73, 4.87, 2.274 - 2.0)  # under seed 001's emitters, 2 m below


def preset(name: str, sensor: str = "ccd", duration_s: float = 60.0, **overrides) -> ScenarioConfig:
    """``hover``, ``walk`` (figure-eight at 0.5 m/s) or ``flight`` (2 m/s, 200 deg/s)."""
    c = CCD_CENTER_M if sensor == "ccd" else PSD_CENTER_M
    s = 1.0 if sensor == "ccd" else 0.45  # the PSD emitters cover a smaller area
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
