"""The Bitcraze positioning dataset: a Crazyflie's uSD log and its motion capture as
lumenpose records, and the dataset's clock map.

- :func:`log_records`: ``fixedFrequency`` events as :class:`ImuSample` (deg/s -> rad/s,
  g -> m/s^2: the filtered 100 Hz log, instantaneous samples), ``lhAngle`` events as one
  :class:`LighthouseSweep` per base-station rotation (its ``correctedAngle``s: the
  calibration removed on board), the on-board position estimate, the LED events.
- :func:`read_mocap`: ``mocapNN.npy`` (Qualisys ms, the markers' centroid; NaN rows where
  a marker was not seen).
- :func:`clock_map`: the Crazyflie clock against the mocap's from the two
  ``activeMarkerModeChanged`` events, which switched the markers on and off: the first and
  the last mocap sample seen. The Crazyflie clock runs ~1.1 % slow: every time the
  estimators see is ``scale * t_log`` (the IMU is integrated on the corrected clock).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lumenpose.sensors.errors import InputError
from lumenpose.sensors.imu import GRAVITY_M_S2
from lumenpose.sensors.lighthouse import LighthouseSystem, load_system_config
from lumenpose.sensors.records import ImuSample, LighthouseSweep, time_order
from lumenpose.sensors.usdlog import UsdLog, read_usd_log

SWEEP_GROUP_S = 2e-3  # lhAngle events of one station closer than this: one rotation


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


def log_records(log: UsdLog, scale: float = 1.0, sigma_rad: float = 5e-4) -> list:
    """IMU samples and sweeps of ``log``, time-ordered, at ``scale * t_log``."""
    ff = log["fixedFrequency"]
    t = ff["t_us"] * (1e-6 * scale)
    gyro = np.deg2rad(np.c_[ff["gyro.x"], ff["gyro.y"], ff["gyro.z"]])
    acc = GRAVITY_M_S2 * np.c_[ff["acc.x"], ff["acc.y"], ff["acc.z"]]
    recs: list = [ImuSample(t[k], gyro[k], acc[k]) for k in range(len(t))]
    a = log["lhAngle"]
    ta = a["t_us"] * (1e-6 * scale)
    bs = a["basestation"].astype(int)
    # a new rotation where the station changes or the events are apart
    new = np.r_[True, (np.diff(bs) != 0) | (np.diff(ta) > SWEEP_GROUP_S * scale)]
    starts = np.flatnonzero(new)
    ends = np.r_[starts[1:], len(a)]
    for i, j in zip(starts, ends, strict=True):
        recs.append(LighthouseSweep(ta[i], bs[i], a["sensor"][i:j], a["sweep"][i:j],
                                    a["correctedAngle"][i:j], sigma_rad))  # fmt: skip
    recs.sort(key=time_order)
    return recs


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
