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
from lumenpose.sensors.imu import INSTANTANEOUS, ImuErrors, ImuSpec, butterworth2_delay_s, undelay
from lumenpose.sensors.records import ImuSample, time_order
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


@pytest.mark.long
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


@pytest.mark.long  # ~3 s of CPU: make test-long (make test stays in 4 min)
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


@pytest.mark.long  # ~3 s of CPU: make test-long (make test stays in 4 min)
def test_getting_the_sample_semantics_wrong_at_100hz_costs_the_track():
    """Instantaneous samples (a real IMU, ROS ``sensor_msgs/Imu``) at 100 Hz: read as what
    they are, the flight is tracked to a fraction of a millimetre; read as interval averages
    (each integrated over the interval before it, half a sample late), it is ~5x worse even
    with the process-noise scale taking up the IMU's error (20x without it)."""
    sc = simulate(
        preset("flight", "ccd", 8.0, imu_rate_hz=100.0, imu_semantics="instantaneous"), seed=2
    )
    right = EkfEstimator(FusionConfig.from_scenario(sc))
    wrong = EkfEstimator(FusionConfig.from_scenario(sc, imu_semantics="interval_average"))
    a_right = ate(right.run(sc.records), sc.truth_at, 4.0, 7.9)
    a_wrong = ate(wrong.run(sc.records), sc.truth_at, 4.0, 7.9)
    assert a_right.pos_rmse_m < 0.5e-3 and right.counters.resets == 0
    assert a_wrong.pos_rmse_m > 4 * a_right.pos_rmse_m


def test_unknown_semantics_is_refused():
    sc = simulate(preset("hover", "ccd", 0.1), seed=0)
    with pytest.raises(InputError, match="imu_semantics"):
        FusionConfig.from_scenario(sc, imu_semantics="averaged")


# -- a filtered IMU (a firmware's low-pass before the samples) --------------------------
LPF = ImuErrors(lowpass_gyro_hz=80.0, lowpass_accel_hz=30.0)


def _flight_100hz(errors, seed: int = 1):
    cfg = preset("flight", "lighthouse", 7.0, imu_rate_hz=100.0,
                 imu_semantics=INSTANTANEOUS, imu_errors=errors)  # fmt: skip
    return simulate(cfg, seed=seed)


def test_the_simulated_low_pass_lags_the_motion_by_its_group_delay():
    """A 2nd-order Butterworth at 30 Hz (the Crazyflie's accelerometer filter) on the
    simulated flight: its samples are the motion of 7.5 ms before (tau = sqrt(2) / w_c),
    to 1/100 of the error of reading them as the motion at their stamp (0.15 m/s^2)."""
    clean = ImuSpec.ideal()
    cfg = preset("flight", "ccd", 3.0, imu=clean, imu_rate_hz=100.0, imu_semantics=INSTANTANEOUS,
                 imu_errors=ImuErrors(lowpass_accel_hz=30.0))  # fmt: skip
    sc = simulate(cfg, seed=0)
    tau = butterworth2_delay_s(30.0)
    assert tau == pytest.approx(7.5026e-3, rel=1e-4)
    t = np.array([s.t_s for s in sc.imu.samples])[50:]  # the filter's start settled
    acc = np.array([s.accel_m_s2 for s in sc.imu.samples])[50:]

    def force(ts):  # the true specific force in the body frame
        return np.array([x.R.T @ (x.a_m_s2 + G) for x in map(sc.trajectory.state, ts)])

    at_stamp = np.abs(acc - force(t)).max()
    delayed = np.abs(acc - force(t - tau)).max()
    assert at_stamp > 0.1 and delayed < 0.01 * at_stamp


def test_undelay_moves_each_channel_back_by_its_delay():
    """Rates linear in time, each channel ``tau`` late: restamped by the gyro's delay,
    the accelerometer read ``tau_a - tau_g`` later between its samples, both are exact;
    across a gap (and at the end) the sample's own accelerometer is kept."""
    t = np.r_[np.arange(0.0, 0.1, 0.01), 0.3, 0.31]  # a 0.21 s gap after 0.09 s
    tg, ta = 2.8e-3, 7.5e-3
    gyro = np.c_[t - tg, 2 * (t - tg), np.zeros_like(t)]
    accel = np.c_[np.zeros_like(t), 3 * (t - ta), np.ones_like(t)]
    t1, g1, a1 = undelay(t, gyro, accel, tg, ta, max_step_s=0.05)
    assert np.allclose(t1, t - tg) and np.array_equal(g1, gyro)
    inside = np.r_[0:9, 10]  # the next sample is 10 ms away
    assert np.allclose(a1[inside, 1], 3 * t1[inside], atol=1e-15)
    assert np.array_equal(a1[[9, 11]], accel[[9, 11]])


def test_the_lag_variance_is_tau_times_the_rate_of_change_over_the_interval():
    """``(tau |u_dot|)^2 T dt``: two segments of one 10 ms interval sum to the whole."""
    for inst in (True, False):
        cur = ImuCursor(0.0, G, np.zeros(3), 0.0, instantaneous=inst, lag_s=(2e-3, 5e-3))
        closing = _sample(0.01, [0.0, 0.3, 0.4], G + [0.0, 0.0, 2.0])  # 50 rad/s^2, 200 m/s^3
        cur.segment_to(4e-3, closing)
        cur.segment_to(0.01, closing)
        vg, va = cur.take_lag()
        assert vg == pytest.approx((2e-3 * 50.0) ** 2 * 0.01 * 0.01)
        assert va == pytest.approx((5e-3 * 200.0) ** 2 * 0.01 * 0.01)
        assert cur.take_lag() == (0.0, 0.0)


@pytest.mark.long
def test_a_filtered_imu_undelayed_and_its_lag_stated_keeps_the_track_consistent():
    """100 Hz samples of a 1 kHz IMU through the Crazyflie's filters (gyro 80 Hz,
    accelerometer 30 Hz) on the simulated flight: read at their stamps they are 2.8 and
    7.5 ms late and the EKF is off by over a millimetre at a NEES over 10 (the
    process-noise scale takes up part of the lag; without it, centimetres and hundreds);
    undelayed and
    the lag's error stated (``imu_lag_*``, as ``FusionConfig.from_scenario`` states the
    filter) it is sub-millimetre and consistent, and so is the batch."""
    sc = _flight_100hz(LPF)
    assert sc.config.imu_errors.filtered
    as_stamped = FusionConfig.from_scenario(sc, imu_lag_gyro_s=0.0, imu_lag_accel_s=0.0)
    late = ate(EkfEstimator(as_stamped).run(sc.records), sc.truth_at, 4.0, 6.9)
    tg, ta = butterworth2_delay_s(80.0), butterworth2_delay_s(30.0)
    cfg = FusionConfig.from_scenario(sc)
    assert (cfg.imu_lag_gyro_s, cfg.imu_lag_accel_s) == (tg, ta)
    imu = sc.imu.samples
    t, g, a = undelay(np.array([s.t_s for s in imu]), np.array([s.gyro_rad_s for s in imu]),
                      np.array([s.accel_m_s2 for s in imu]), tg, ta, cfg.imu_gap_s)  # fmt: skip
    optical = [r for r in sc.records if not isinstance(r, ImuSample)]
    records = sorted(optical + [ImuSample(*x) for x in zip(t, g, a, strict=True)], key=time_order)
    ekf = EkfEstimator(cfg)
    good = ate(ekf.run(records), sc.truth_at, 4.0, 6.9)
    assert late.pos_rmse_m > 1e-3 and late.nees_mean > 10
    assert good.pos_rmse_m < 1e-3 and good.nees_mean < 9.0 and ekf.counters.resets == 0
    assert late.pos_rmse_m > 1.5 * good.pos_rmse_m
    batch = ate(BatchEstimator(cfg, covariances=False).run(records), sc.truth_at, 4.0, 6.9)
    assert batch.pos_rmse_m < good.pos_rmse_m


def test_a_filter_the_simulator_cannot_run_is_refused_naming_why():
    """A filter rate that is no multiple of the output rate, a cutoff at or above its
    Nyquist frequency, or interval-average samples from a filtered IMU: InputError."""
    traj_cfg = dict(imu_rate_hz=300.0, imu_semantics=INSTANTANEOUS)
    for errors, says, extra in [
        (ImuErrors(lowpass_accel_hz=30.0, lowpass_rate_hz=1000.0), "multiple of rate_hz", {}),
        (ImuErrors(lowpass_accel_hz=600.0, lowpass_rate_hz=1200.0), "below 600 Hz", {}),
        (LPF, "instantaneous samples", {"imu_semantics": "interval_average"}),
    ]:
        with pytest.raises(InputError, match=says):
            simulate(preset("hover", "ccd", 0.1, **{**traj_cfg, **extra}, imu_errors=errors), 0)


def test_a_simulated_usd_log_needs_the_firmwares_filters(tmp_path):
    """``write_simulated_flight`` writes what the reader undoes: an IMU that is not filtered
    as the firmware filters it is refused, naming the filters."""
    from lumenpose.sensors.bitcraze import write_simulated_flight

    sc = simulate(preset("hover", "lighthouse", 0.2, imu_rate_hz=100.0,
                         imu_semantics=INSTANTANEOUS), 0)  # fmt: skip
    with pytest.raises(InputError, match="imu_errors=FIRMWARE_IMU"):
        write_simulated_flight(sc, tmp_path)
    assert not (tmp_path / "log00").exists()
