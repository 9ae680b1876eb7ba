"""The Bitcraze positioning dataset: a Crazyflie's uSD log and its motion capture as
lumenpose records, and the dataset's clock map.

- :func:`log_records`: ``fixedFrequency`` events as :class:`ImuSample` (deg/s -> rad/s,
  g -> m/s^2: the filtered 100 Hz log, instantaneous samples, moved back by the
  firmware's filter delays), ``lhAngle`` events as one
  :class:`LighthouseSweep` per base-station rotation (its ``correctedAngle``s: the
  calibration removed on board), the on-board position estimate, the LED events.
- :func:`read_mocap`: ``mocapNN.npy`` (Qualisys ms, the markers' centroid; NaN rows where
  a marker was not seen).
- :func:`evaluate` (``lumenpose dataset bitcraze``): the estimators and the on-board
  estimate, scored by one procedure (:func:`score`), TUM files, a report, a plot.
- :func:`clock_map`: the Crazyflie clock against the mocap's from the two
  ``activeMarkerModeChanged`` events, which switched the markers on and off: the first and
  the last mocap sample seen. The Crazyflie clock runs ~1.1 % slow: every time the
  estimators see is ``scale * t_log`` (the IMU is integrated on the corrected clock).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from lumenpose.sensors.errors import InputError
from lumenpose.sensors.imu import GRAVITY_M_S2, ImuErrors, ImuSpec, undelay
from lumenpose.sensors.lighthouse import (
    LH2_BEAM_PHASE_RAD,
    LighthouseSystem,
    crossing_phase_rad,
    load_system_config,
    rotor_hz,
)
from lumenpose.sensors.records import ImuSample, LighthouseSweep, time_order
from lumenpose.sensors.usdlog import UsdLog, read_usd_log

SWEEP_GROUP_S = 2e-3  # lhAngle events of one station closer than this: one rotation
#: the firmware's 2nd-order low-pass filters (crazyflie-firmware sensors_bmi088_bmp388.c,
#: lpf2p at the 1 kHz IMU rate) before the log's 100 Hz samples: they lag the motion
GYRO_LPF_HZ = 80.0
ACCEL_LPF_HZ = 30.0
#: a simulated IMU as the firmware logs it (the 1 kHz chip through those filters)
FIRMWARE_IMU = ImuErrors(lowpass_gyro_hz=GYRO_LPF_HZ, lowpass_accel_hz=ACCEL_LPF_HZ)
#: one station alone leaves the range along its ray to the deck's 3 cm photodiode
#: baseline (sigma ~ r^2 sigma_angle / b: 0.1-0.3 m at 3-5 m; a hand-held log sees both
#: stations in only ~22 % of its 40 ms windows): a restart there would start from that
#: station's sweeps
LOST_SIGMA_M = 1.0
IMU_GAP_S = 0.1  # the log's IMU stream pauses up to 70 ms on uSD writes
#: a sweep's angle departs from its linearisation by ~d^2 / (2 r^2) at a position error
#: d: at r = 2 m a tenth of its 0.5 mrad sigma up to d = 20 mm; the iterated update
#: (FusionConfig.iterate_above_m, 2 mm for micrometre CCD readings) pays only above that
ITERATE_ABOVE_M = 0.02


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


def run_log_publisher(args) -> int:
    """``lumenpose publish-device --source usdlog:PATH``: a Crazyflie uSD log published as
    if live, on the log's clock, at ``--speed`` (0: at once): its IMU on ``imu``, its
    sweeps on ``lighthouse``, a map with the stations of ``--system-config`` (default: the
    ``system-config.yaml`` beside the log), the IMU's noise as measured in the log and the
    time offset to be estimated; a JSON line of counts at the end."""
    import json
    import sys
    import time

    from lumenpose.sensors.imu import INSTANTANEOUS

    from . import codec
    from .anchors import map_doc, new_session
    from .publisher import agent_publishers, key_of, paced
    from .session import announce_ready, session_from_args, stop_event

    path = Path(args.source.removeprefix("usdlog:"))
    try:
        log = read_usd_log(path)
        system = load_system_config(args.system_config or path.parent / "system-config.yaml")
    except InputError as exc:
        print(f"publish-device: {exc}", file=sys.stderr)
        return 2
    records = log_records(log)
    doc = map_doc(system.layout(), "lighthouse", measured_imu_spec(log), INSTANTANEOUS,
                  new_session(), estimate_time_offset=True, lighthouse=system,
                  imu_lag_s=FIRMWARE_IMU.lag_s)  # fmt: skip
    anchors = codec.encode_json(codec.ANCHORS, doc)
    counts = {"imu": 0, "lighthouse": 0}
    stop = stop_event()
    t_end = time.monotonic() + args.max_s if args.max_s else np.inf
    with session_from_args(args) as s:
        pubs = agent_publishers(
            s, args.prefix, args.agent, anchors, {"device/status": codec.STATUS}
        )
        time.sleep(args.startup_s)
        pubs["anchors"].put(anchors)
        token = announce_ready(s, args.prefix, "device")  # noqa: F841 - publishing from now on
        next_map = time.monotonic() + 1.0
        for r in paced(records, args.speed, stop):
            kind = key_of(r)
            pubs[kind].put(codec.encode(r))
            counts[kind] += 1
            if time.monotonic() >= next_map:
                pubs["anchors"].put(anchors)
                next_map += 1.0
            if time.monotonic() >= t_end:
                break
        final = {"agent": args.agent, "source": args.source, "final": True, "published": counts,
                 "crc_ok": log.crc_ok, "truncated_at": log.truncated_at}  # fmt: skip
        pubs["device/status"].put(codec.encode_json(codec.STATUS, final))
        print(json.dumps(final), flush=True)
        time.sleep(0.2)
    return 0


# -- evaluation (``lumenpose dataset bitcraze``) ----------------------------------------

GAP_S, AFTER_GAP_S = 0.25, 1.0  # the dataset's rule for Kalman runs: a sweep gap, then 1 s
CROSSING_DELTA_MAX = 0.1  # ... and for crossing-beam runs: the beams' miss distance,
#: and the mocap samples scored: those this close to a fix (with it, the on-board fixes
#: score 27.0 / 23.8 mm on lh2_crossingBeam_move/log00 / log01, the dataset's own figures)
CROSSING_NEAR_S = 0.005
REFINE_S = 0.1  # start and end clock offsets refined within this (the dataset's +-100 ms)
ESTIMATORS = ("ekf", "ekf_stations", "fixed_lag", "batch", "batch_stations", "batch_calibrated",
              "onboard")  # fmt: skip
#: ``batch_stations``: the batch with each station's pose refined about system-config.yaml
#: with these prior sigmas (loose: the corrections found on log00 are up to 50 mm, 17 mrad,
#: and priors four times looser give the same score)
STATION_SIGMA_M, STATION_SIGMA_RAD = 0.05, 0.02
#: ``batch_calibrated``: also each sweep's phase and tilt, with this prior sigma (the
#: on-board calibration leaves ~0.3 mrad median residuals on these logs: a prior of 1 mrad
#: lets the graph correct that much without pulling it to zero)
SWEEP_SIGMA_RAD = 1e-3


def flight_config(fl: Flight):
    """The fusion configuration of a flight (:func:`log_config`)."""
    return log_config(fl.log, fl.system)


def log_config(log: UsdLog, system: LighthouseSystem):
    """The fusion configuration of a uSD log: its stations, the deck at the body origin,
    the IMU as :func:`measured_imu_spec` finds it (instantaneous samples) lagging by the
    firmware's low-pass filters (:data:`GYRO_LPF_HZ`, :data:`ACCEL_LPF_HZ`), the time offset
    estimated (the sweeps' processing latency against the filtered IMU), IMU gaps from
    0.1 s (the log's stream pauses up to 70 ms on uSD writes), a restart only when the
    position sigma passes :data:`LOST_SIGMA_M`, an iterated update only above
    :data:`ITERATE_ABOVE_M`."""
    from lumenpose.fusion.config import FusionConfig
    from lumenpose.sensors.imu import INSTANTANEOUS

    lag_gyro_s, lag_accel_s = FIRMWARE_IMU.lag_s
    return FusionConfig(
        layout=system.layout(), imu=measured_imu_spec(log), lighthouse=system,
        imu_semantics=INSTANTANEOUS, estimate_time_offset=True, imu_gap_s=IMU_GAP_S,
        imu_lag_gyro_s=lag_gyro_s, imu_lag_accel_s=lag_accel_s, lost_sigma_m=LOST_SIGMA_M,
        iterate_above_m=ITERATE_ABOVE_M,
    )  # fmt: skip


def onboard_estimate(fl: Flight) -> tuple[np.ndarray, np.ndarray]:
    """``(t_log_s, p)`` of the Crazyflie's own estimate: its EKF's ``stateEstimate``, or
    the crossing-beam fixes where the log has them."""
    cb = fl.log["lhCrossingBeam"]
    if len(cb):
        return cb["t_us"] * 1e-6, np.c_[cb["x"], cb["y"], cb["z"]].astype(float)
    ff = fl.log["fixedFrequency"]
    return ff["t_us"] * 1e-6, np.c_[ff["stateEstimate.x"], ff["stateEstimate.y"],
                                     ff["stateEstimate.z"]].astype(float)  # fmt: skip


def dataset_mask(fl: Flight, t_log_s: np.ndarray) -> np.ndarray:
    """The dataset's own scoring set at mocap times ``t_log_s`` (log clock): for a
    crossing-beam run the samples within ``CROSSING_NEAR_S`` of a fix with ``delta < 0.1``
    (each fix against the mocap at its time: the fixes come ~50 Hz with gaps up to 0.5 s,
    hand-held at ~3 m/s, so an estimate interpolated across a gap is not the fix's); for a
    Kalman run all but those from each gap over 0.25 s in the sweeps until 1 s after it."""
    cb = fl.log["lhCrossingBeam"]
    if len(cb):
        tc = cb["t_us"] * 1e-6
        k = np.clip(np.searchsorted(tc, t_log_s), 1, len(tc) - 1)
        k -= (t_log_s - tc[k - 1]) < (tc[k] - t_log_s)
        near = np.abs(tc[k] - t_log_s) < CROSSING_NEAR_S
        return near & (cb["delta"][k] < CROSSING_DELTA_MAX)
    ta = fl.log["lhAngle"]["t_us"] * 1e-6
    keep = np.ones(len(t_log_s), bool)
    for i in np.flatnonzero(np.diff(ta) > GAP_S):
        keep &= ~((t_log_s > ta[i]) & (t_log_s < ta[i + 1] + AFTER_GAP_S))
    return keep


def _kabsch_errors(e: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Distances after the rigid fit (rotation, translation) of ``e`` onto ``m``."""
    from lumenpose.fusion.snapshot import svd_transform

    R, t = svd_transform(m, e)  # m = R e + t
    return np.linalg.norm(e @ R.T + t - m, axis=1)


def _matched(fl: Flight, t_est_log: np.ndarray, subset: str, d0: float, d1: float):
    """``(t_log_s, mocap_p)``: the mocap-valid samples of ``subset`` in the estimate's span,
    their times mapped to the log clock with the start and end offsets ``d0``, ``d1``."""
    valid = np.isfinite(fl.mocap_p_m).all(axis=1)
    t_m = fl.mocap_t_s[valid] / fl.scale  # log clock, before the refinement
    t = t_m + d0 + (d1 - d0) * (t_m - t_m[0]) / (t_m[-1] - t_m[0])
    keep = (t >= t_est_log[0]) & (t <= t_est_log[-1])
    if subset == "dataset":
        keep &= dataset_mask(fl, t)
    return t[keep], fl.mocap_p_m[valid][keep]


def _at(t_s: np.ndarray, t_est: np.ndarray, p_est: np.ndarray) -> np.ndarray:
    return np.c_[[np.interp(t_s, t_est, p_est[:, i]) for i in range(3)]].T


def aligned_errors(fl: Flight, t_est_log: np.ndarray, p_est: np.ndarray, subset: str):
    """``(t_log_s, errors_m, d0_s, d1_s)`` of an estimate at the mocap's samples, by the
    dataset's procedure: the LED events' clock map, its start and end offsets ``d0``,
    ``d1`` refined on a grid within ``REFINE_S`` (10 ms, then 1 ms steps), then a rigid
    fit. ``subset``: ``"dataset"`` (:func:`dataset_mask`) or ``"all"`` (every mocap-valid
    sample in the estimate's span); ``t_log_s``: the samples scored, on the log's clock."""

    def errors(d0: float, d1: float) -> tuple[np.ndarray, np.ndarray]:
        t, m = _matched(fl, t_est_log, subset, d0, d1)
        return _kabsch_errors(_at(t, t_est_log, p_est), m), t

    best = (np.inf, 0.0, 0.0)
    for step, half in ((0.01, REFINE_S), (0.001, 0.01)):
        c0, c1 = best[1], best[2]
        grid = np.arange(-half, half + step / 2, step)
        for d0 in c0 + grid:
            for d1 in c1 + grid:
                err = errors(d0, d1)[0]
                if len(err) and err.mean() < best[0]:
                    best = (float(err.mean()), float(d0), float(d1))
    err, t = errors(best[1], best[2])
    return t, err, best[1], best[2]


LEVER_BLOCK_S = 1.0  # the lever arm's sigma: its errors taken as correlated over this long


def lever_arm(fl: Flight, t_est_log, p_est, R_est, subset: str = "all", offsets=None) -> dict:
    """The lever arm ``l`` (body frame) from the estimate's deck to the mocap's marker
    centroid, with the rigid fit: ``m = Rf (p + R l) + tf`` on the samples and clock
    offsets of :func:`aligned_errors` (``R`` the estimate's nearest attitude), alternately
    ``Rf`` by Kabsch and ``(tf, l)`` by joint least squares (``l``'s height is nearly the
    translation's where the attitude barely tilts: solved apart, they converge slowly).
    Its sigma: the least squares' with the residual variance, times the root of the
    samples per ``LEVER_BLOCK_S`` (the errors are correlated over seconds). Also the
    errors' mean after the fit with it. ``offsets``: ``(d0, d1)`` of an alignment already
    made (None: made here)."""
    from lumenpose.fusion.snapshot import svd_transform

    t_log = np.asarray(t_est_log)
    d0, d1 = aligned_errors(fl, t_log, p_est, subset)[2:] if offsets is None else offsets
    t, m = _matched(fl, t_log, subset, d0, d1)
    p = _at(t, t_log, p_est)
    R = np.asarray(R_est)[np.clip(np.searchsorted(t_log, t), 0, len(t_log) - 1)]
    lever, n = np.zeros(3), len(t)
    for _ in range(20):
        Rf, _ = svd_transform(m, p + np.einsum("nij,j->ni", R, lever))
        A = np.concatenate([np.tile(np.eye(3), (n, 1, 1)), np.einsum("ij,njk->nik", Rf, R)], 2)
        b = m - p @ Rf.T
        N = np.einsum("nki,nkj->ij", A, A)
        x = np.linalg.solve(N, np.einsum("nki,nk->i", A, b))
        lever = x[3:]  # x[:3]: the fit's translation
    res = b - np.einsum("nij,j->ni", A, x)
    per_block = n / max(1.0, (t[-1] - t[0]) / LEVER_BLOCK_S)
    cov = np.linalg.inv(N) * (np.sum(res**2) / (3 * n - 6)) * per_block
    return {
        "l_mm": (1e3 * lever).tolist(),
        "sigma_mm": (1e3 * np.sqrt(np.diag(cov)[3:])).tolist(),
        "mean_mm": 1e3 * float(np.linalg.norm(res, axis=1).mean()),
        "subset": subset,
    }


def score(fl: Flight, t_est_log: np.ndarray, p_est: np.ndarray, subset: str) -> dict:
    """The errors of :func:`aligned_errors` (mm): mean, median, RMSE, p95, max; coverage:
    the share of the mocap-valid samples scored."""
    return _scores(fl, *aligned_errors(fl, t_est_log, p_est, subset))


def _scores(fl: Flight, t, err, d0: float, d1: float) -> dict:
    """:func:`score` of an alignment's ``(t_log_s, errors_m, d0_s, d1_s)``."""
    err = err * 1e3
    n_valid = int(np.isfinite(fl.mocap_p_m).all(axis=1).sum())
    return {
        "mean_mm": float(err.mean()), "median_mm": float(np.median(err)),
        "rmse_mm": float(np.sqrt(np.mean(err**2))), "p95_mm": float(np.percentile(err, 95)),
        "max_mm": float(err.max()), "coverage": float(len(t) / n_valid),
        "samples": len(t), "clock_start_offset_ms": 1e3 * d0, "clock_end_offset_ms": 1e3 * d1,
    }  # fmt: skip


@dataclass
class EstimatorRun:
    """One estimator on a flight: its estimate on the log's clock, what the report adds
    (``batch_stations``: each station's correction; ``batch_calibrated``: each station's
    and each sweep's phase and tilt; ``ekf``: its innovations per station)
    and the EKF's innovations (:attr:`EkfEstimator.innovations`, corrected clock)."""

    t_log_s: np.ndarray
    p_m: np.ndarray
    R: np.ndarray | None
    report: dict = field(default_factory=dict)
    innovations: list | None = None
    #: subset -> :func:`aligned_errors` of the estimate (made by :func:`evaluate`)
    aligned: dict = field(default_factory=dict)


def run_estimator(fl: Flight, name: str, config=None) -> EstimatorRun:
    """Estimator ``name`` on the flight (``"onboard"``: the log's own). Estimates are made
    on the corrected clock and returned on the log's; the fixed-lag smoother takes the
    stations as given (and no time offset: the EKF alone estimates it)."""
    if name == "onboard":
        t, p = onboard_estimate(fl)
        return EstimatorRun(t, p, None)
    from lumenpose.fusion.ekf import EkfEstimator
    from lumenpose.fusion.graph import BatchEstimator, FixedLagEstimator

    cfg = flight_config(fl) if config is None else config
    extra: dict = {}
    innovations = None
    refined = replace(cfg, station_sigma_m=STATION_SIGMA_M, station_sigma_rad=STATION_SIGMA_RAD)
    if name in ("ekf", "ekf_stations"):
        ekf = EkfEstimator(refined if name == "ekf_stations" else cfg, record_innovations=True)
        tr = ekf.run(fl.records)
        innovations = ekf.innovations
        extra["innovations"] = innovation_summary(innovations)
        if name == "ekf_stations":
            extra["stations"] = ekf_station_corrections(ekf, fl.system)
    elif name == "fixed_lag":
        tr = FixedLagEstimator(cfg.with_stations_fixed()).run(fl.records)
    elif name in ("batch", "batch_stations", "batch_calibrated"):
        if name == "batch_calibrated":
            refined = replace(refined, sweep_sigma_rad=SWEEP_SIGMA_RAD)
        batch = BatchEstimator(refined if name != "batch" else cfg, covariances=False)
        tr = batch.run(fl.records)
        if name != "batch":
            extra["stations"] = station_corrections(
                batch.result, fl.system, batch.station_covariances
            )
    else:
        raise InputError(f"unknown estimator {name!r} (one of {', '.join(ESTIMATORS)})")
    return EstimatorRun(np.asarray(tr.t_s) / fl.scale, tr.positions, np.asarray(tr.R), extra,
                        innovations)  # fmt: skip


def innovation_summary(innovations) -> dict:
    """Per base station: the EKF's sweep innovations' mean and RMS (mrad), and the share
    its gate rejected."""
    out = {}
    for bs in sorted({k[1] for _, k, _, _ in innovations}):
        y = np.array([v for _, k, v, _ in innovations if k[1] == bs])
        r = np.array([q for _, k, _, q in innovations if k[1] == bs])
        out[str(bs)] = {"mean_mrad": 1e3 * float(y.mean()),
                        "rms_mrad": 1e3 * float(np.sqrt(np.mean(y**2))),
                        "rejected": float(np.mean(r > 1.0)), "readings": len(y)}  # fmt: skip
    return out


def station_corrections(values, system, covariances=None) -> dict:
    """Each refined station's pose against system-config.yaml, in the station's own axes:
    ``dtheta_mrad`` (rotation) and ``do_mm`` (origin), with their marginal sigmas where
    ``covariances`` (``BatchEstimator.station_covariances``) has them."""
    import gtsam

    from lumenpose.fusion.models.lighthouse_sweep import calibration_key, station_key

    out = {}
    for bs, st in system.stations.items():
        key = station_key(bs)
        if not values.exists(key):
            continue
        d = gtsam.Pose3(gtsam.Rot3(st.R), st.origin_m).localCoordinates(values.atPose3(key))
        out[str(bs)] = {"dtheta_mrad": (1e3 * d[:3]).tolist(), "do_mm": (1e3 * d[3:]).tolist()}
        if covariances and key in covariances:
            sig = np.sqrt(np.diag(covariances[key]))
            out[str(bs)].update(dtheta_sigma_mrad=(1e3 * sig[:3]).tolist(),
                                do_sigma_mm=(1e3 * sig[3:]).tolist())  # fmt: skip
        ck = calibration_key(bs)
        if values.exists(ck):  # [phase, tilt] of sweeps 0 and 1
            c = 1e3 * values.atVector(ck)
            out[str(bs)].update(dphase_mrad=c[0::2].tolist(), dtilt_mrad=c[1::2].tolist())
            if covariances and ck in covariances:
                sig = 1e3 * np.sqrt(np.diag(covariances[ck]))
                out[str(bs)].update(dphase_sigma_mrad=sig[0::2].tolist(),
                                    dtilt_sigma_mrad=sig[1::2].tolist())  # fmt: skip
    return out


def ekf_station_corrections(ekf, system) -> dict:
    """:func:`station_corrections` of an EKF that refines the stations (its final
    estimate and sigmas)."""
    import gtsam

    from lumenpose.fusion.models.lighthouse_sweep import station_key

    values, cov = gtsam.Values(), {}
    for bs, (st, P) in ekf.stations.items():
        values.insert(station_key(bs), gtsam.Pose3(gtsam.Rot3(st.R), st.origin_m))
        cov[station_key(bs)] = P
    return station_corrections(values, system, cov)


def write_tum(path: Path, t_s: np.ndarray, p: np.ndarray, R) -> None:
    """TUM lines ``t x y z qx qy qz qw``; identity attitude where the estimate has none."""
    from lumenpose.sensors.frames import quat_wxyz

    q = (
        np.tile([1.0, 0.0, 0.0, 0.0], (len(t_s), 1))
        if R is None
        else np.array([quat_wxyz(r) for r in R])
    )
    rows = np.c_[t_s, p, q[:, 1:], q[:, :1]]
    np.savetxt(path, rows, fmt="%.9f")


def evaluate(directory, log_nn: int, out, estimators=("ekf", "onboard"), plot: bool = True,
             lever: bool = False) -> dict:  # fmt: skip
    """``lumenpose dataset bitcraze``: each estimator on ``DIR/logNN``, scored by one
    procedure (:func:`score`) on both subsets; ``OUT/<estimator>.tum`` unaligned (the log's
    own time stamps, the Lighthouse frame), ``OUT/report.json``, and the plots of
    :func:`~lumenpose.transport.plots.lighthouse_plots`; ``lever``: each estimate with an
    attitude also gets its :func:`lever_arm` fit (the scores stay without it)."""
    import json
    import time

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fl = load_flight(directory, log_nn)
    report: dict = {
        "log": str(Path(directory) / f"log{log_nn:02d}"),
        "clock_scale": fl.scale,
        "imu": measured_imu_spec(fl.log).__dict__,
        "estimators": {},
    }
    runs = {}
    for name in estimators:
        t0 = time.perf_counter()
        run = runs[name] = run_estimator(fl, name)
        el = time.perf_counter() - t0
        write_tum(out / f"{name}.tum", run.t_log_s, run.p_m, run.R)
        run.aligned = {s: aligned_errors(fl, run.t_log_s, run.p_m, s) for s in ("dataset", "all")}
        entry = report["estimators"][name] = {
            "seconds": el,
            **{s: _scores(fl, *a) for s, a in run.aligned.items()},
            **run.report,
        }
        if lever and run.R is not None:  # the deck-to-markers lever arm, fitted
            offsets = run.aligned["all"][2:]
            entry["lever_arm"] = lever_arm(fl, run.t_log_s, run.p_m, run.R, offsets=offsets)
    (out / "report.json").write_text(json.dumps(report, indent=1))
    if plot:
        from .plots import lighthouse_plots

        lighthouse_plots(fl, runs, out)
    return report
