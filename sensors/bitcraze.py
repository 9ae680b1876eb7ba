"""The Bitcraze positioning dataset on disk and the Crazyflie firmware's conventions.

A Crazyflie's uSD log and its motion capture as lumenpose records, and the dataset's clock
map (the log's format itself: :mod:`lumenpose.sensors.usdlog`):

- :func:`log_records`: ``fixedFrequency`` events as :class:`ImuSample` (deg/s -> rad/s,
  g -> m/s^2: the filtered 100 Hz log, instantaneous samples, moved back by the
  firmware's filter delays), ``lhAngle`` events as one
  :class:`LighthouseSweep` per base-station rotation (its ``correctedAngle``s: the
  calibration removed on board).
- :func:`read_mocap`: ``mocapNN.npy`` (Qualisys ms, the markers' centroid; NaN rows where
  a marker was not seen); :func:`load_flight`: a log, its mocap and stations as a
  :class:`Flight`; :func:`write_simulated_flight`: a simulated flight as a dataset folder.
- :func:`clock_map`: the Crazyflie clock against the mocap's from the two
  ``activeMarkerModeChanged`` events, which switched the markers on and off: the first and
  the last mocap sample seen. The Crazyflie clock runs ~1.1 % slow: every time the
  estimators see is ``scale * t_log`` (the IMU is integrated on the corrected clock).

Scoring against the mocap: :mod:`lumenpose.fusion.mocap`; the estimators' configuration
for such a log: :mod:`lumenpose.fusion.crazyflie`; ``lumenpose dataset bitcraze``:
:mod:`lumenpose.transport.dataset`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import InputError
from .imu import GRAVITY_M_S2, ImuErrors, ImuSpec, undelay
from .lighthouse import (
    LH2_BEAM_PHASE_RAD,
    LighthouseSystem,
    crossing_phase_rad,
    load_system_config,
    rotor_hz,
)
from .records import ImuSample, LighthouseSweep, time_order
from .usdlog import UsdLog, read_usd_log

SWEEP_GROUP_S = 2e-3  # lhAngle events of one station closer than this: one rotation
#: the firmware's 2nd-order low-pass filters (crazyflie-firmware sensors_bmi088_bmp388.c,
#: lpf2p at the 1 kHz IMU rate) before the log's 100 Hz samples: they lag the motion
GYRO_LPF_HZ = 80.0
ACCEL_LPF_HZ = 30.0
#: a simulated IMU as the firmware logs it (the 1 kHz chip through those filters)
FIRMWARE_IMU = ImuErrors(lowpass_gyro_hz=GYRO_LPF_HZ, lowpass_accel_hz=ACCEL_LPF_HZ)
IMU_GAP_S = 0.1  # the log's IMU stream pauses up to 70 ms on uSD writes


@dataclass
class Flight:
    """One log with its mocap: ``records`` on the corrected clock (``scale * t_log``)."""

    log: UsdLog
    system: LighthouseSystem
    records: list
    scale: float  # mocap seconds per Crazyflie second
    offset_s: float  # t_mocap = scale * t_log + offset_s
    mocap_t_s: np.ndarray  # mocap time mapped to the corrected clock (scale * t_log)
    mocap_p_m: np.ndarray  # (N, 3), NaN rows where not seen
    onboard_t_s: np.ndarray  # corrected clock
    onboard_p_m: np.ndarray


def read_mocap(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``(t_s, p_m (N, 3))`` of a ``mocapNN.npy``."""
    try:
        a = np.load(path)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a mocap array ({exc})") from None
    if a.ndim != 2 or a.shape[1] != 4:
        raise InputError(f"{path}: a mocap array is N x 4 (ms, x, y, z), got {a.shape}")
    return a[:, 0] * 1e-3, a[:, 1:4]


def clock_map(led_log_s: np.ndarray, mocap_t_s: np.ndarray, mocap_p: np.ndarray):
    """``(scale, offset)`` with ``t_mocap = scale * t_log + offset``: the LED events (on,
    off) against the first and last mocap sample with every marker seen."""
    if len(led_log_s) != 2:
        raise InputError(f"the clock map needs 2 LED events, the log has {len(led_log_s)}")
    seen = np.flatnonzero(np.isfinite(mocap_p).all(axis=1))
    if len(seen) < 2:
        raise InputError("the mocap never saw the markers")
    m0, m1 = mocap_t_s[seen[0]], mocap_t_s[seen[-1]]
    scale = (m1 - m0) / (led_log_s[1] - led_log_s[0])
    return float(scale), float(m0 - scale * led_log_s[0])


def log_records(log: UsdLog, scale: float = 1.0, sigma_rad: float = 5e-4,
                beam_phase_rad: float = LH2_BEAM_PHASE_RAD) -> list:  # fmt: skip
    """IMU samples and sweeps of ``log``, time-ordered, at ``scale * t_log``: one
    :class:`LighthouseSweep` per sweep of a station's rotation, at the instant its plane
    crossed the deck (:func:`crossing_offsets_s`).

    A burst of ``lhAngle`` events (closer than ``SWEEP_GROUP_S``) holds one or both
    stations' rotations (crossing-beam runs log both, interleaved, whenever either is
    processed): its events are grouped by station. A station's rotation whose every
    angle repeats its previous one exactly is the firmware's stale copy, logged again
    later (12 ms on a stick moving 3 m/s is 36 mm): dropped, counted in the returned
    list's ``stale`` attribute. The IMU samples are moved back by the firmware's filter
    delays (:func:`~lumenpose.sensors.imu.undelay`, :data:`GYRO_LPF_HZ`, :data:`ACCEL_LPF_HZ`)."""
    ff = log["fixedFrequency"]
    t = ff["t_us"] * (1e-6 * scale)
    gyro = np.deg2rad(np.c_[ff["gyro.x"], ff["gyro.y"], ff["gyro.z"]])
    acc = GRAVITY_M_S2 * np.c_[ff["acc.x"], ff["acc.y"], ff["acc.z"]]
    t, gyro, acc = undelay(t, gyro, acc, *FIRMWARE_IMU.lag_s, IMU_GAP_S)
    recs = _Records(ImuSample(t[k], gyro[k], acc[k]) for k in range(len(t)))
    a = log["lhAngle"]
    ta = a["t_us"] * (1e-6 * scale)
    bs = a["basestation"].astype(int)
    burst = np.cumsum(np.r_[True, np.diff(ta) > SWEEP_GROUP_S * scale])
    # each (burst, station): one rotation, its events in log order
    order = np.lexsort((np.arange(len(a)), bs, burst))
    key = burst[order] * 64 + bs[order]
    starts = np.flatnonzero(np.r_[True, np.diff(key) != 0])
    ends = np.r_[starts[1:], len(a)]
    period = rotor_periods_s(ta[order[starts]], bs[order[starts]])
    last: dict[int, tuple] = {}
    for i, j in zip(starts, ends, strict=True):
        idx = order[i:j]
        b, sw, ang, sen = bs[idx[0]], a["sweep"][idx], a["correctedAngle"][idx], a["sensor"][idx]
        seen = (tuple(sen), tuple(sw), tuple(ang))
        if last.get(b) == seen:
            recs.stale += 1
            continue
        last[b] = seen
        for w in (0, 1):
            k = sw == w
            if not k.any():
                continue
            dt = crossing_offset_s(float(np.mean(ang[k])), w, period[b], beam_phase_rad)
            recs.append(LighthouseSweep(ta[idx[0]] + dt, b, sen[k], sw[k], ang[k], sigma_rad))
    recs.sort(key=time_order)
    return recs


class _Records(list):
    """:func:`log_records`' list, with the stale rotations it dropped."""

    stale = 0


def rotor_periods_s(t_s: np.ndarray, bs: np.ndarray) -> dict[int, float]:
    """Each station's rotor period: the median interval between its rotations' events
    (missed rotations, at twice or more, left out); its channel's nominal one
    (:func:`~lumenpose.sensors.lighthouse.rotor_hz`) where the log has too few rotations
    to tell."""
    out = {}
    for b in np.unique(bs):
        d = np.diff(t_s[bs == b])
        nominal = 1.0 / rotor_hz(b)
        d = d[(d > 0.5 * nominal) & (d < 1.5 * nominal)]
        out[int(b)] = float(np.median(d)) if len(d) >= 3 else nominal
    return out


def crossing_offset_s(
    alpha_rad: float, sweep: int, period_s: float, beam_phase_rad: float
) -> float:
    """When sweep ``sweep``'s plane crossed a photodiode at angle ``alpha``, relative to the
    rotation's other crossings: the rotor is at :func:`crossing_phase_rad` then,
    ``period_s`` per turn. The firmware stamps the
    whole rotation when it processes it, after the last crossing: the offset is measured
    back from there, the full turn ``-period_s`` (a constant the time-offset state takes
    up)."""
    phase = float(crossing_phase_rad(alpha_rad, sweep, beam_phase_rad))
    return (phase / (2.0 * math.pi) - 1.0) * period_s


def measured_imu_spec(log: UsdLog, base: ImuSpec | None = None) -> ImuSpec:
    """``base`` (BMI088-class) with the white noise the log's IMU shows: per axis, the
    robust (MAD) sigma of second differences, ``var(x_{k+1} - 2 x_k + x_{k-1}) = 6
    sigma^2``, which smooth motion barely enters at 100 Hz; the largest axis, as a
    density ``sigma sqrt(dt)``, and never below ``base``'s. A flying Crazyflie's rotors
    shake its filtered IMU 5-12x the datasheet's noise (lh2_kalman_flight/log00); an EKF
    told the datasheet's trusts it that much too far."""
    base = ImuSpec.bmi088() if base is None else base
    ff = log["fixedFrequency"]
    dt = float(np.median(np.diff(ff["t_us"]))) * 1e-6

    def density(x: np.ndarray) -> float:
        d2 = x[2:] - 2.0 * x[1:-1] + x[:-2]
        mad = 1.4826 * np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0)
        return float(np.max(mad) / math.sqrt(6.0) * math.sqrt(dt))

    gyro = np.deg2rad(np.c_[ff["gyro.x"], ff["gyro.y"], ff["gyro.z"]])
    acc = GRAVITY_M_S2 * np.c_[ff["acc.x"], ff["acc.y"], ff["acc.z"]]
    return replace(
        base,
        gyro_noise_rad_s_rthz=max(base.gyro_noise_rad_s_rthz, density(gyro)),
        accel_noise_m_s2_rthz=max(base.accel_noise_m_s2_rthz, density(acc)),
        name=f"{base.name}, noise measured in the log",
    )


def load_flight(directory: str | Path, log_nn: int = 0) -> Flight:
    d = Path(directory)
    log = read_usd_log(d / f"log{log_nn:02d}")
    system = load_system_config(d / "system-config.yaml")
    mt, mp = read_mocap(d / f"mocap{log_nn:02d}.npy")
    led = log["activeMarkerModeChanged"]["t_us"] * 1e-6
    scale, offset = clock_map(led, mt, mp)
    ff = log["fixedFrequency"]
    return Flight(
        log, system, log_records(log, scale), scale, offset,
        mt - offset, mp, ff["t_us"] * (1e-6 * scale),
        np.c_[ff["stateEstimate.x"], ff["stateEstimate.y"], ff["stateEstimate.z"]],
    )  # fmt: skip


def write_simulated_flight(scenario, directory, log_nn: int = 0, scale: float = 1.011,
                           led_s: tuple[float, float] = (0.5, 0.5),
                           markers_m=(0.0, 0.0, 0.0)) -> None:  # fmt: skip
    """A simulated Lighthouse flight as a dataset folder: ``logNN`` (the IMU in deg/s and g
    as ``fixedFrequency`` with the truth as ``stateEstimate``, each station's rotation as
    ``lhAngle`` events stamped at its end as the firmware stamps them, the LED events
    ``led_s`` after the start and before the end), ``mocapNN.npy`` (300 Hz truth between
    the LED events, at ``markers_m`` in the body frame) and ``system-config.yaml``; the
    Crazyflie clock runs ``scale`` times slow (``t_log = t / scale``). :func:`load_flight`
    reads it back. The scenario's IMU must be filtered as the firmware filters it
    (``imu_errors`` with :data:`FIRMWARE_IMU`'s filters): the reader undoes their delay."""
    import yaml

    from lumenpose.sensors.usdlog import write_usd_log

    e = scenario.config.imu_errors
    filters = (e.lowpass_gyro_hz, e.lowpass_accel_hz) if e is not None else (0.0, 0.0)
    if filters != (GYRO_LPF_HZ, ACCEL_LPF_HZ):
        raise InputError(
            f"a uSD log's IMU is filtered at {GYRO_LPF_HZ:g} / {ACCEL_LPF_HZ:g} Hz (gyro / "
            f"accelerometer), this scenario's at {filters[0]:g} / {filters[1]:g}: simulate "
            "with imu_errors=FIRMWARE_IMU"
        )
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    system, traj = scenario.lighthouse, scenario.trajectory
    imu = [r for r in scenario.records if isinstance(r, ImuSample)]
    t = np.array([r.t_s for r in imu])
    gyro = np.rad2deg([r.gyro_rad_s for r in imu])
    acc = np.array([r.accel_m_s2 for r in imu]) / GRAVITY_M_S2
    truth = np.array([traj.pose(x)[1] for x in t])
    f4 = np.float32
    ff = {"t_us": np.round(t / scale * 1e6)}
    for i, ax in enumerate("xyz"):
        ff |= {f"gyro.{ax}": gyro[:, i].astype(f4), f"acc.{ax}": acc[:, i].astype(f4),
               f"stateEstimate.{ax}": truth[:, i].astype(f4)}  # fmt: skip
    rows = []  # (t_stamp, station, sweep, sensor, angle): a rotation's events share its end
    for r in scenario.records:
        if isinstance(r, LighthouseSweep):
            end = r.t_s - crossing_offset_s(
                float(np.mean(r.angles_rad)),
                int(r.sweeps[0]),
                1.0 / rotor_hz(r.base_station),
                LH2_BEAM_PHASE_RAD,
            )
            rows += [
                (end, r.base_station, w, k, a)
                for k, w, a in zip(r.sensors, r.sweeps, r.angles_rad, strict=True)
            ]
    rows.sort(key=lambda x: (round(x[0], 5), x[1], x[2], x[3]))
    a = np.array(rows)
    t_end = t[-1]
    led = np.array([led_s[0], t_end - led_s[1]])
    write_usd_log(d / f"log{log_nn:02d}", {
        "fixedFrequency": ff,
        "lhAngle": {"t_us": np.round(a[:, 0] / scale * 1e6),
                    "basestation": a[:, 1].astype(np.uint8), "sweep": a[:, 2].astype(np.uint8),
                    "sensor": a[:, 3].astype(np.uint8), "correctedAngle": a[:, 4].astype(f4)},
        "activeMarkerModeChanged": {"t_us": np.round(led / scale * 1e6),
                                    "mode": np.array([1, 0], np.uint8)},
        "lhCrossingBeam": {"t_us": np.zeros(0), **{k: np.zeros(0, f4)
                                                    for k in ("x", "y", "z", "delta")}},
    })  # fmt: skip
    tm = np.arange(0.0, t_end, 1.0 / 300.0)
    pm = np.array([p + R @ np.asarray(markers_m, float) for R, p in map(traj.pose, tm)])
    pm[(tm < led[0]) | (tm > led[1])] = np.nan
    np.save(d / f"mocap{log_nn:02d}.npy", np.c_[1e3 * tm, pm])
    cal = {k: 0.0 for k in ("phase", "tilt", "curve", "gibmag", "gibphase", "ogeemag",
                             "ogeephase")}  # fmt: skip
    doc = {
        "type": "lighthouse_system_configuration",
        "version": "1",
        "geos": {
            bs: {"origin": st.origin_m.tolist(), "rotation": st.R.tolist(), "valid": True}
            for bs, st in system.stations.items()
        },
        "calibs": {bs: {"sweeps": [cal, cal], "valid": True} for bs in system.stations},
    }
    (d / "system-config.yaml").write_text(yaml.safe_dump(doc), encoding="utf-8")
