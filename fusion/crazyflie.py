"""The estimators' configuration for a Crazyflie uSD log (the Bitcraze dataset's flights,
:mod:`lumenpose.sensors.bitcraze`): its stations, its firmware's filtered IMU, its gaps."""

from __future__ import annotations

from lumenpose.sensors.agent import SensorSetup
from lumenpose.sensors.bitcraze import FIRMWARE_IMU, IMU_GAP_S, Flight, measured_imu_spec
from lumenpose.sensors.imu import INSTANTANEOUS
from lumenpose.sensors.lighthouse import LighthouseSystem
from lumenpose.sensors.usdlog import UsdLog

from .config import FusionConfig

#: one station alone leaves the range along its ray to the deck's 3 cm photodiode
#: baseline (sigma ~ r^2 sigma_angle / b: 0.1-0.3 m at 3-5 m; a hand-held log sees both
#: stations in only ~22 % of its 40 ms windows): a restart there would start from that
#: station's sweeps
LOST_SIGMA_M = 1.0
#: a sweep's angle departs from its linearisation by ~d^2 / (2 r^2) at a position error
#: d: at r = 2 m a tenth of its 0.5 mrad sigma up to d = 20 mm; the iterated update
#: (FusionConfig.iterate_above_m, 2 mm for micrometre CCD readings) pays only above that
ITERATE_ABOVE_M = 0.02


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
    lag_gyro_s, lag_accel_s = FIRMWARE_IMU.lag_s
    deck = SensorSetup("lighthouse", system, estimate_time_offset=True)
    return FusionConfig(
        layout=system.layout(), imu=measured_imu_spec(log), sensors=(deck,),
        imu_semantics=INSTANTANEOUS, imu_gap_s=IMU_GAP_S,
        imu_lag_gyro_s=lag_gyro_s, imu_lag_accel_s=lag_accel_s, lost_sigma_m=LOST_SIGMA_M,
        iterate_above_m=ITERATE_ABOVE_M,
    )  # fmt: skip
