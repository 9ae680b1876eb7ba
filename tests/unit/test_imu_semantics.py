"""What an IMU sample means, and epochs between samples (``lumenpose.fusion.imu.ImuCursor``)."""

import gtsam
import numpy as np
import pytest

from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator
from lumenpose.fusion.evaluation import ate
from lumenpose.fusion.graph import BatchEstimator
from lumenpose.fusion.imu import ImuCursor, preintegration_params
from lumenpose.sensors.errors import InputError
from lumenpose.sensors.frames import so3_exp
from lumenpose.sensors.imu import ImuSpec
from lumenpose.sensors.records import ImuSample
from lumenpose.sensors.scenario import preset, simulate

G = np.array([0.0, 0.0, 9.81])


def _sample(t, gyro, accel=G):
    return ImuSample(t, np.asarray(gyro, float), np.asarray(accel, float))


def test_an_epoch_inside_an_interval_takes_the_sample_that_closes_it():
    cur = ImuCursor(0.0, G, np.zeros(3), 0.0)  # interval averages, the last one was 0 rad/s
    closing = _sample(5e-3, [0.0, 0.0, 2.0])
    a, w, dt = cur.segment_to(2e-3, closing)  # an epoch at 2 ms, inside (0, 5 ms]
    assert dt == pytest.approx(2e-3) and np.allclose(w, [0, 0, 2.0])
    a, w, dt = cur.segment_to(5e-3, closing)  # the rest of the interval
    assert dt == pytest.approx(3e-3) and np.allclose(w, [0, 0, 2.0])
    assert cur.t_real_s == 5e-3 and np.allclose(cur.gyro, [0, 0, 2.0])


def _velocity_error(T: float, compensated: bool, n_epochs: int = 0) -> float:
    """Rates linear over [0, T] about a fixed axis, a linearly changing body force: the
    error of the segments' velocity increment (GTSAM's scheme) against the exact one."""
    axis = np.array([0.0, 0.6, 0.8])
    w0, w1 = 2.0 * axis, 6.0 * axis
    f0, f1 = np.array([1.0, 0.0, 9.81]), np.array([0.0, 2.0, 9.0])
    params = preintegration_params(ImuSpec.ideal())
    pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
    cur = ImuCursor(0.0, f0, w0, 0.0, instantaneous=True)
    closing = _sample(T, w1, f1)
    for t in [*np.linspace(0, T, n_epochs + 2)[1:-1], T]:
        t0 = cur.t_s
        a, w, dt = cur.segment_to(t, closing)
        if not compensated:  # the plain trapezoid mean of the segment
            a = f0 + (f1 - f0) * (0.5 * (t0 + t) / T)
        pim.integrateMeasurement(a, w, dt)
    ts = np.linspace(0.0, T, 20001)
    phi = [axis * (2 * t + 2 * t * t / T) for t in ts]  # |w| = 2 + 4 t / T
    f = [so3_exp(p) @ (f0 + (f1 - f0) * t / T) for p, t in zip(phi, ts, strict=True)]
    dv = np.trapezoid(f, ts, axis=0)
    assert np.allclose(pim.deltaRij().matrix(), so3_exp(phi[-1]), atol=1e-12)  # coning
    return float(np.linalg.norm(pim.deltaVij() - dv))


def test_instantaneous_segments_integrate_linear_rates_to_third_order():
    """The coning and sculling terms: the rotation exact (fixed axis), the velocity error
    O(dt^3) (halving dt divides it by ~8) where the plain trapezoid mean is O(dt^2), ~30x
    worse at 10 ms; epochs splitting the interval change nothing."""
    e10, e5 = _velocity_error(10e-3, True), _velocity_error(5e-3, True)
    assert 6.0 < e10 / e5 < 10.0
    assert _velocity_error(10e-3, True, n_epochs=3) < 0.3 * e10  # shorter segments: better
    plain10, plain5 = _velocity_error(10e-3, False), _velocity_error(5e-3, False)
    assert 3.0 < plain10 / plain5 < 5.0 and plain10 > 20 * e10


@pytest.fixture(scope="module")
def flight_200hz():
    return simulate(preset("flight", "ccd", 6.5, imu_rate_hz=200.0), seed=1)


def test_200hz_imu_with_detections_between_samples_tracks_a_fast_flight(flight_200hz):
    """Two detections per 5 ms IMU interval on a 200 deg/s flight. Holding the previous
    sample up to an epoch instead (the interval the next sample averages) cost 520 mm and
    45 restarts."""
    sc = flight_200hz
    cfg = FusionConfig.from_scenario(sc)
    ekf = EkfEstimator(cfg)
    acc = ate(ekf.run(sc.records), sc.truth_at, 4.0, 6.4)
    assert acc.pos_rmse_m < 0.5e-3 and ekf.counters.resets == 0
    assert acc.nees_mean < 12.6  # the 6-dof pose NEES: consistent, not 10^5
    batch = ate(BatchEstimator(cfg, covariances=False).run(sc.records), sc.truth_at, 4.0, 6.4)
    assert batch.pos_rmse_m < 0.5 * acc.pos_rmse_m


def test_getting_the_sample_semantics_wrong_at_100hz_costs_the_track():
    """Instantaneous samples (a real IMU, ROS ``sensor_msgs/Imu``) at 100 Hz: read as what
    they are, the flight is tracked to a fraction of a millimetre; read as interval averages
    (each integrated over the interval before it, half a sample late), it is lost."""
    sc = simulate(
        preset("flight", "ccd", 8.0, imu_rate_hz=100.0, imu_semantics="instantaneous"), seed=2
    )
    right = EkfEstimator(FusionConfig.from_scenario(sc))
    wrong = EkfEstimator(FusionConfig.from_scenario(sc, imu_semantics="interval_average"))
    a_right = ate(right.run(sc.records), sc.truth_at, 4.0, 7.9)
    a_wrong = ate(wrong.run(sc.records), sc.truth_at, 4.0, 7.9)
    assert a_right.pos_rmse_m < 0.5e-3 and right.counters.resets == 0
    assert a_wrong.pos_rmse_m > 20 * a_right.pos_rmse_m


def test_unknown_semantics_is_refused():
    sc = simulate(preset("hover", "ccd", 0.1), seed=0)
    with pytest.raises(InputError, match="imu_semantics"):
        FusionConfig.from_scenario(sc, imu_semantics="averaged")
