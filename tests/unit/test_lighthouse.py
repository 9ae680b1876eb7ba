"""Lighthouse: the uSD log reader, the LH2 sweep model and its Jacobians, the dataset's
clock map (the dataset tests read ``$LUMENPOSE_DATA/bitcraze-lh2`` and skip without it)."""

import os
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from lumenpose.fusion.models.lighthouse_sweep import predict_sweeps
from lumenpose.fusion.numerical import numerical_pose_jacobian
from lumenpose.sensors.agent import SensorSetup
from lumenpose.sensors.errors import InputError
from lumenpose.sensors.frames import so3_exp
from lumenpose.sensors.lighthouse import (
    DECK_SENSORS_M,
    BaseStation,
    SweepCalibration,
    load_system_config,
    sweep_angle,
)
from lumenpose.sensors.records import LighthouseSweep
from lumenpose.sensors.usdlog import read_usd_log

DATA = Path(os.environ.get("LUMENPOSE_DATA", "/nonexistent")) / "bitcraze-lh2"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason="no $LUMENPOSE_DATA/bitcraze-lh2")


def _deck(system) -> tuple:
    """A Lighthouse deck at the body's origin, ``system``'s stations."""
    return (SensorSetup("lighthouse", system),)


def _log_bytes(n_imu: int = 5, n_angle: int = 3) -> tuple[bytes, list[int]]:
    """A version-2 log with two event types; returns the bytes and each record's offset."""
    head = b"\xbc" + struct.pack("<HH", 2, 2)
    head += struct.pack("<H", 7) + b"imu\0" + struct.pack("<H", 2) + b"gyro.x(f)\0" + b"acc.z(f)\0"
    head += struct.pack("<H", 1) + b"lhAngle\0" + struct.pack("<H", 2) + b"sensor(B)\0angle(f)\0"
    body, offsets = b"", []
    for k in range(max(n_imu, n_angle)):
        if k < n_imu:
            offsets.append(len(head) + len(body))
            body += struct.pack("<HQff", 7, 1000 * k, 0.5 * k, 1.0)
        if k < n_angle:
            offsets.append(len(head) + len(body))
            body += struct.pack("<HQBf", 1, 1000 * k + 10, k % 4, 0.1 * k)
    data = head + body
    return data + struct.pack("<I", zlib.crc32(data)), offsets


def test_the_reader_decodes_every_record_and_checks_the_crc(tmp_path):
    data, _ = _log_bytes()
    f = tmp_path / "log00"
    f.write_bytes(data)
    log = read_usd_log(f)
    assert log.crc_ok and log.truncated_at is None and log.version == 2
    imu, ang = log["imu"], log["lhAngle"]
    assert list(imu["t_us"]) == [0, 1000, 2000, 3000, 4000]
    assert np.allclose(imu["gyro.x"], [0, 0.5, 1.0, 1.5, 2.0]) and np.all(imu["acc.z"] == 1.0)
    assert list(ang["sensor"]) == [0, 1, 2] and np.allclose(ang["angle"], [0, 0.1, 0.2])
    with pytest.raises(InputError, match="no 'gps' events"):
        log["gps"]


def test_a_truncated_or_corrupted_log_keeps_the_records_before_the_damage(tmp_path):
    data, offsets = _log_bytes()
    f = tmp_path / "cut"
    f.write_bytes(data[: offsets[5] + 7])  # cut inside the 6th record
    log = read_usd_log(f)
    assert not log.crc_ok and log.truncated_at == offsets[5]
    assert len(log["imu"]) + len(log["lhAngle"]) == 5
    bad = bytearray(data)
    bad[offsets[4]] = 0x55  # the 5th record's type id: unknown
    f.write_bytes(bytes(bad))
    log = read_usd_log(f)
    assert not log.crc_ok and log.truncated_at == offsets[4]
    assert len(log["imu"]) + len(log["lhAngle"]) == 4
    for content, says in [
        (b"\x00" + data[1:], "byte 0 is not 0xBC"),
        (data[:1] + struct.pack("<H", 9) + data[3:], "version 9 at byte 1"),
        (data[:20], "header cut at byte"),
    ]:
        f.write_bytes(content)
        with pytest.raises(InputError, match=says):
            read_usd_log(f)


def _station() -> BaseStation:
    R = so3_exp(np.array([0.3, -0.6, 2.0]))
    return BaseStation(np.array([-2.0, 0.5, 3.0]), R, (SweepCalibration(), SweepCalibration()))


def test_the_sweep_jacobian_is_the_numerical_derivative():
    st = _station()
    R, t = so3_exp(np.array([0.1, -0.05, 0.7])), np.array([0.3, -0.2, 0.4])
    D = np.repeat(DECK_SENSORS_M + [0.0, 0.0, 0.02], 2, axis=0)  # each crossed by both
    sweeps = np.tile([0, 1], 4)
    alpha, H = predict_sweeps(st, D, sweeps, R, t)
    Hn = numerical_pose_jacobian(lambda R_, t_: predict_sweeps(st, D, sweeps, R_, t_)[0], R, t)
    assert H.shape == (8, 6) and np.allclose(H, Hn, atol=1e-8)
    for k in range(8):
        want = float(sweep_angle(st.in_station(t + R @ D[k]), sweeps[k]))
        assert alpha[k] == pytest.approx(want, abs=1e-15)


def test_the_plane_factor_is_the_angle_residual_in_sigmas():
    """GTSAM's ``GPSFactorArm`` with the light plane's rank-one weight, built 1 mm and
    2 mrad off the true pose: zero on the plane (exact); its whitened Jacobian is the angle
    model's ``H / sigma`` to 1e-3 (the weight frozen where it was built), and off the plane
    its whitened residual is ``(alpha - z) / sigma`` to 1e-3 sigma."""
    import gtsam

    from lumenpose.fusion.config import FusionConfig
    from lumenpose.fusion.models.lighthouse_sweep import LighthouseSweepModel, wrap
    from lumenpose.sensors.imu import ImuSpec
    from lumenpose.sensors.layouts import Layout
    from lumenpose.sensors.lighthouse import LighthouseSystem
    from lumenpose.sensors.records import LighthouseSweep

    st = _station()
    layout = Layout(np.array([1]), st.origin_m[None], np.full(1, np.nan))
    system = LighthouseSystem({0: st})
    cfg = FusionConfig(
        layout=layout,
        imu=ImuSpec.bmi088(),
        sensors=_deck(system),
        robust_k=None,
    )
    model = LighthouseSweepModel(cfg)
    R, t = so3_exp(np.array([0.1, -0.05, 0.7])), st.origin_m + st.R @ [2.0, 0.3, -0.4]
    sensors, sweeps, sigma = np.repeat(np.arange(4), 2), np.tile([0, 1], 4), 5e-4
    z = predict_sweeps(st, model.d_body[sensors], sweeps, R, t)[0]
    rec = LighthouseSweep(0.0, 0, sensors, sweeps, z, sigma)
    R1, t1 = R @ so3_exp(np.array([0.002, -0.001, 0.002])), t + np.array([1e-3, -5e-4, 7e-4])
    factors = model.factors(rec, 0, None, at=(R1, t1))
    assert len(factors) == 8
    for pose, tol in (((R, t), 1e-9), ((R1, t1), 1e-3)):
        v = gtsam.Values()
        v.insert(0, gtsam.Pose3(gtsam.Rot3(pose[0]), pose[1]))
        h, H = predict_sweeps(st, model.d_body[sensors], sweeps, *pose)
        for k, f in enumerate(factors):
            A, b = f.linearize(v).jacobian()
            sign = np.sign(A[0] @ H[k])
            assert -b[0] * sign == pytest.approx(wrap(h[k] - z[k]) / sigma, abs=tol)
            assert np.allclose(A[0] * sign, H[k] / sigma, atol=1e-3 * np.abs(H[k]).max() / sigma)
            assert not A[1:].any()


def test_a_station_sigma_that_is_negative_or_not_finite_is_refused():
    from lumenpose.fusion.config import FusionConfig
    from lumenpose.sensors.imu import ImuSpec
    from lumenpose.sensors.layouts import Layout

    layout = Layout(np.array([1]), np.zeros((1, 3)), np.full(1, np.nan))
    for bad in ({"station_sigma_m": -0.01}, {"station_sigma_rad": float("nan")}):
        with pytest.raises(InputError, match=next(iter(bad))):
            FusionConfig(layout=layout, imu=ImuSpec.bmi088(), **bad)
    ok = FusionConfig(layout=layout, imu=ImuSpec.bmi088(), station_sigma_rad=0.02)
    assert ok.refines_stations and not ok.with_stations_fixed().refines_stations


def test_the_station_refining_factor_has_the_numerical_jacobians():
    """With ``station_sigma_*`` > 0 a record is one CustomFactor on the body pose and the
    station's pose: its residual is the angle model's, its Jacobians in both poses the
    central differences of it (GTSAM's retraction)."""
    import gtsam

    from lumenpose.fusion.config import FusionConfig
    from lumenpose.fusion.models.lighthouse_sweep import LighthouseSweepModel
    from lumenpose.sensors.imu import ImuSpec
    from lumenpose.sensors.layouts import Layout
    from lumenpose.sensors.lighthouse import LighthouseSystem
    from lumenpose.sensors.records import LighthouseSweep

    st = _station()
    layout = Layout(np.array([1]), st.origin_m[None], np.full(1, np.nan))
    system = LighthouseSystem({0: st})
    cfg = FusionConfig(layout=layout, imu=ImuSpec.bmi088(), sensors=_deck(system),
                       robust_k=None, station_sigma_m=0.01, station_sigma_rad=0.01)  # fmt: skip
    model = LighthouseSweepModel(cfg)
    R, t = so3_exp(np.array([0.1, -0.05, 0.7])), st.origin_m + st.R @ [2.0, 0.3, -0.4]
    sensors, sweeps = np.repeat(np.arange(4), 2), np.tile([0, 1], 4)
    z = predict_sweeps(st, model.d_body[sensors], sweeps, R, t)[0] + 1e-4
    rec = LighthouseSweep(0.0, 0, sensors, sweeps, z, 5e-4)
    (f,) = model.factors(rec, 0, lambda bs: model.anchor_symbol(bs))
    X0, S0 = gtsam.Pose3(gtsam.Rot3(R), t), model.anchor_value(0)

    def residual(X, S):
        v = gtsam.Values()
        v.insert(0, X)
        v.insert(model.anchor_symbol(0), S)
        return f.unwhitenedError(v)

    assert np.allclose(residual(X0, S0), -1e-4, atol=1e-12)
    v = gtsam.Values()
    v.insert(0, X0)
    v.insert(model.anchor_symbol(0), S0)
    A, _ = f.linearize(v).jacobian()  # whitened: 1 / sigma
    e = 1e-6
    for block, pose in ((0, 0), (6, 1)):
        num = np.empty((8, 6))
        for j in range(6):
            dx = np.zeros(6)
            dx[j] = e
            plus = [X0.retract(dx), S0] if pose == 0 else [X0, S0.retract(dx)]
            minus = [X0.retract(-dx), S0] if pose == 0 else [X0, S0.retract(-dx)]
            num[:, j] = (residual(*plus) - residual(*minus)) / (2 * e)
        assert np.allclose(A[:, block : block + 6] * 5e-4, num, atol=1e-7)


def test_the_calibration_moves_the_raw_angle_as_the_firmware_model():
    """With no calibration the raw angle is the ideal one; ``phase`` shifts it, ``tilt``
    turns the plane, ``gibmag`` adds its harmonic."""
    s = np.array([2.0, 0.4, -1.1])
    ideal = BaseStation(np.zeros(3), np.eye(3))
    assert ideal.raw_angle(s, 0) == pytest.approx(float(sweep_angle(s, 0)), abs=1e-15)
    cal = SweepCalibration(phase=0.003, tilt=0.01, gibmag=0.002, gibphase=0.5)
    st = BaseStation(np.zeros(3), np.eye(3), (cal, cal))
    ax = np.arctan2(s[1], s[0])
    want = ax + np.arcsin(s[2] * np.tan(np.pi / 6 - 0.01) / np.hypot(*s[:2]))
    assert st.raw_angle(s, 1) == pytest.approx(want - 0.003 + 0.002 * np.cos(ax + 0.5), abs=1e-12)


@needs_data
def test_the_dataset_log_reads_whole_and_its_angles_fit_the_ideal_planes():
    """``lh2_kalman_flight/log00``: CRC good, no truncation; its ``correctedAngle``s against
    Eq. (1) at the on-board position (level, yaw 0) are ~0.3 mrad median, as the dataset's
    README measured; the LED events' clock map gives the README's scale (1.0110-1.0112,
    refined there on a +-100 ms grid) to 2e-4: the first and last mocap samples are 3.3 ms
    apart."""
    from lumenpose.sensors.bitcraze import load_flight

    fl = load_flight(DATA / "lh2_kalman_flight", 0)
    assert fl.log.crc_ok and fl.log.truncated_at is None
    assert 1.0109 <= fl.scale <= 1.0113
    a, ff = fl.log["lhAngle"], fl.log["fixedFrequency"]
    P = np.c_[ff["stateEstimate.x"], ff["stateEstimate.y"], ff["stateEstimate.z"]]
    m = (a["t_us"] > 40e6) & (a["t_us"] < 120e6)
    a = a[m]
    p = np.array([np.interp(a["t_us"], ff["t_us"], P[:, i]) for i in range(3)]).T
    p = p + DECK_SENSORS_M[a["sensor"]]
    res = []
    for bs, st in fl.system.stations.items():
        for sweep in (0, 1):
            k = (a["basestation"] == bs) & (a["sweep"] == sweep)
            res.append(a["correctedAngle"][k] - sweep_angle(st.in_station(p[k]), sweep))
    res = np.abs(np.concatenate(res))
    assert 0.1e-3 < np.median(res) < 0.6e-3


@needs_data
def test_the_system_config_reads_and_a_bad_one_names_itself(tmp_path):
    system = load_system_config(DATA / "lh2_kalman_flight" / "system-config.yaml")
    assert sorted(system.stations) == [0, 1]
    st = system.stations[1]
    assert np.allclose(st.R @ st.R.T, np.eye(3), atol=1e-5)
    assert st.calibration[1].phase == pytest.approx(-0.003292083740234375)
    f = tmp_path / "bad.yaml"
    f.write_text("type: something_else\n")
    with pytest.raises(InputError, match="bad.yaml: not a Lighthouse system config"):
        load_system_config(f)


def test_the_snapshot_finds_the_pose_from_two_stations():
    """Noise-free sweeps of two stations at a known pose (yawed 100 deg, tilted): the
    crossing beam and Gauss-Newton give it back (from a level seed at 8 yaws)."""
    from lumenpose.fusion.config import FusionConfig
    from lumenpose.fusion.models.lighthouse_sweep import LighthouseSweepModel, snapshot_pose
    from lumenpose.sensors.imu import ImuSpec
    from lumenpose.sensors.layouts import Layout
    from lumenpose.sensors.lighthouse import LighthouseSystem
    from lumenpose.sensors.records import LighthouseSweep

    a = BaseStation(np.array([-2.7, -0.4, 3.1]), so3_exp(np.array([0.0, 0.62, 0.0])))
    b = BaseStation(np.array([0.3, -3.2, 3.2]), so3_exp(np.array([-0.6, 0.0, 1.57])))
    system = LighthouseSystem({0: a, 1: b})
    layout = Layout(np.array([1, 2]), np.array([a.origin_m, b.origin_m]), np.full(2, np.nan))
    cfg = FusionConfig(layout=layout, imu=ImuSpec.bmi088(), sensors=_deck(system))
    model = LighthouseSweepModel(cfg)
    R = so3_exp(np.array([0.05, -0.03, 0.0])) @ so3_exp(np.array([0.0, 0.0, np.deg2rad(100)]))
    t = np.array([-0.8, -0.9, 0.6])
    sensors, sweeps = np.repeat(np.arange(4), 2), np.tile([0, 1], 4)
    recs = []
    for bs, st in system.stations.items():
        ang = [sweep_angle(st.in_station(t + R @ DECK_SENSORS_M[s]), w)
               for s, w in zip(sensors, sweeps, strict=True)]  # fmt: skip
        recs.append(LighthouseSweep(0.0, bs, sensors, sweeps, ang, 5e-4))
    up_body = R.T @ [0.0, 0.0, 1.0]
    R_hat, t_hat, cost, n, cov = snapshot_pose(model, recs, up_body)
    assert n == 16 and cost < 1e-12
    assert np.allclose(R_hat, R, atol=1e-7) and np.allclose(t_hat, t, atol=1e-7)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_a_malformed_sweep_or_an_unknown_station_is_refused_precisely():
    from lumenpose.fusion.config import FusionConfig
    from lumenpose.fusion.errors import UnknownAnchorError
    from lumenpose.fusion.models.lighthouse_sweep import LighthouseSweepModel
    from lumenpose.sensors.imu import ImuSpec
    from lumenpose.sensors.layouts import Layout
    from lumenpose.sensors.lighthouse import LighthouseSystem
    from lumenpose.sensors.records import LighthouseSweep

    for args, says in [
        ((0.0, 0, [0, 1], [0], [0.1]), "K sensors, sweeps and angles"),
        ((0.0, 0, [0], [2], [0.1]), "0 or 1"),
        ((0.0, 0, [0], [0], [np.nan]), "finite, within pi"),
        ((0.0, 0, [0], [0], [4.0]), "finite, within pi"),
        ((float("inf"), 0, [0], [0], [0.1]), "t_s must be finite"),
    ]:
        with pytest.raises(InputError, match=says):
            LighthouseSweep(*args)
    with pytest.raises(InputError, match="sigma_rad must be positive"):
        LighthouseSweep(0.0, 0, [0], [0], [0.1], sigma_rad=0.0)
    st = _station()
    cfg = FusionConfig(
        layout=Layout(np.array([1]), st.origin_m[None], np.full(1, np.nan)),
        imu=ImuSpec.bmi088(),
        sensors=_deck(LighthouseSystem({0: st})),
    )
    model = LighthouseSweepModel(cfg)
    model.check(LighthouseSweep(0.0, 0, [3], [1], [0.1]))
    with pytest.raises(UnknownAnchorError, match="base station 5"):
        model.check(LighthouseSweep(0.0, 5, [0], [0], [0.1]))
    with pytest.raises(UnknownAnchorError, match="photodiode 4"):
        model.check(LighthouseSweep(0.0, 0, [4], [0], [0.1]))


def _synthetic_flight(scale=1.011, lag_s=0.02):
    """A flight whose estimate is the truth in another frame: mocap at 300 Hz on a clock
    ``scale`` times the log's and ``lag_s`` behind the LED events' map; sweeps with one
    0.5 s gap at 10 s."""
    from lumenpose.sensors.bitcraze import Flight
    from lumenpose.sensors.usdlog import UsdLog

    def circle(t):
        return np.c_[np.cos(0.7 * t), np.sin(0.7 * t), 1.0 + 0.2 * np.sin(1.3 * t)]

    t_log = np.arange(1.0, 19.0, 1.0 / 300.0)  # the instants the mocap saw, log clock
    mocap_p = circle(t_log)
    mocap_p[:30] = np.nan  # markers not yet seen
    ta = np.r_[np.arange(0.0, 10.0, 0.01), np.arange(10.5, 20.0, 0.01)]
    angles = np.zeros(len(ta), [("t_us", "<u8")])
    angles["t_us"] = np.round(ta * 1e6)
    beams = np.zeros(0, [("t_us", "<u8"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                         ("delta", "<f4")])  # fmt: skip
    log = UsdLog("synthetic", 2, {"lhAngle": angles, "lhCrossingBeam": beams})
    fl = Flight(log, None, [], scale, 0.0, scale * (t_log - lag_s), mocap_p, t_log, mocap_p)
    R = so3_exp(np.array([0.01, -0.02, 1.2]))
    t_est = np.arange(0.0, 20.0, 0.005)
    return fl, t_est, circle(t_est) @ R.T + [0.5, -1.0, 0.1]


@pytest.mark.long  # ~5 s of CPU: make test-long (make test stays in 4 min)
def test_the_score_finds_the_clock_and_the_frame_and_applies_the_datasets_subset():
    from lumenpose.fusion.mocap import score

    fl, t_est, p_est = _synthetic_flight()
    everything = score(fl, t_est, p_est, "all")
    assert everything["mean_mm"] < 0.05 and everything["max_mm"] < 0.2
    assert everything["clock_start_offset_ms"] == pytest.approx(20.0, abs=1.0)
    assert everything["clock_end_offset_ms"] == pytest.approx(20.0, abs=1.0)
    assert everything["coverage"] == 1.0
    subset = score(fl, t_est, p_est, "dataset")  # no samples from 10.0 s to 11.5 s
    assert subset["coverage"] == pytest.approx(1.0 - 1.5 / 17.9, abs=0.01)
    assert subset["mean_mm"] < 0.05
    bent = p_est + np.c_[np.zeros((len(t_est), 2)), 0.01 * np.sin(3.0 * t_est)]  # 10 mm in z
    assert 4.0 < score(fl, t_est, bent, "all")["mean_mm"] < 8.0  # mean |10 sin| = 6.4


def test_the_dataset_command_names_a_missing_folder(tmp_path, capsys):
    from lumenpose.transport.cli import main

    assert main(["dataset", "bitcraze", str(tmp_path / "nowhere"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nowhere" in err[0]


def _simulated_flight(system, duration_s: float, seed: int):
    """A 1 m/s figure-eight seen by ``system``'s stations (each sweep at 50 Hz, the two
    stations interleaved, angle noise 1e-4 rad) and a 100 Hz instantaneous BMI088-class
    IMU: ``(records, trajectory)``."""
    from lumenpose.sensors.imu import INSTANTANEOUS, ImuSpec, synthesize_imu
    from lumenpose.sensors.records import LighthouseSweep, time_order
    from lumenpose.sensors.trajectory import figure_eight

    rng = np.random.default_rng(seed)
    traj = figure_eight([0.0, 0.0, 1.0], 1.0, duration_s=duration_s + 1.0)
    imu = synthesize_imu(traj, ImuSpec.bmi088(), 100.0, duration_s, rng, semantics=INSTANTANEOUS)
    recs = list(imu.samples)
    for k, t in enumerate(np.arange(0.0015, duration_s, 0.005)):
        bs, sweep = (k // 2) % 2, k % 2
        R, p = traj.pose(t)
        st = system.stations[bs]
        ang = sweep_angle(st.in_station(p + DECK_SENSORS_M @ R.T), sweep)
        ang = ang + rng.normal(0.0, 1e-4, 4)
        recs.append(LighthouseSweep(float(t), bs, np.arange(4), np.full(4, sweep), ang, 1e-4))
    return sorted(recs, key=time_order), traj


def _rigid_error_mm(traj, tr, after_s: float = 2.0) -> float:
    """RMS position error (mm) of estimate ``tr`` after ``after_s``, after the rigid fit
    onto the truth ``traj`` (the frame itself is only held by the stations' priors)."""
    from lumenpose.fusion.snapshot import svd_transform

    keep = np.asarray(tr.t_s) > after_s
    truth = np.array([traj.pose(x)[1] for x in np.asarray(tr.t_s)[keep]])
    R, c = svd_transform(truth, tr.positions[keep])
    return 1e3 * float(np.sqrt(np.mean(np.sum((tr.positions[keep] @ R.T + c - truth) ** 2, 1))))


@pytest.mark.long  # a Gauss-Newton batch of ~9 s: make test-long
def test_the_batch_refines_a_misplaced_station():
    """Station 0 given 30 mm and 10 mrad off its true pose: the batch that takes it as
    given is distorted by it (> 4 mm after a rigid fit), the batch that refines the
    stations (prior 5 cm, 20 mrad) puts the two stations' relative pose back within 10 mm
    and 3 mrad (given: 30 mm, 10 mrad) and the trajectory under 1 mm. Fails without the
    station variables or their Jacobian."""
    import dataclasses

    import gtsam

    from lumenpose.fusion.config import FusionConfig
    from lumenpose.fusion.graph import BatchEstimator
    from lumenpose.fusion.models.lighthouse_sweep import station_key
    from lumenpose.sensors.imu import INSTANTANEOUS, ImuSpec
    from lumenpose.sensors.layouts import Layout
    from lumenpose.sensors.lighthouse import LighthouseSystem
    from lumenpose.transport.dataset import station_corrections

    a = BaseStation(np.array([-2.0, -1.5, 2.6]), so3_exp(np.array([0.0, 0.5, 0.6])))
    b = BaseStation(np.array([2.0, -1.8, 2.6]), so3_exp(np.array([0.0, 0.5, 2.4])))
    true = LighthouseSystem({0: a, 1: b})
    recs, traj = _simulated_flight(true, 8.0, seed=3)
    wrong_a = BaseStation(a.origin_m + [0.03, 0.0, 0.0], a.R @ so3_exp(np.array([0.0, 0.0, 0.01])))
    given = LighthouseSystem({0: wrong_a, 1: b})
    layout = Layout(np.array([1, 2]), np.array([a.origin_m, b.origin_m]), np.full(2, np.nan))
    cfg = FusionConfig(layout=layout, imu=ImuSpec.bmi088(), sensors=_deck(given),
                       imu_semantics=INSTANTANEOUS, imu_gap_s=0.1)  # fmt: skip

    fixed = BatchEstimator(cfg, covariances=False).run(recs)
    refining = dataclasses.replace(cfg, station_sigma_m=0.05, station_sigma_rad=0.02)
    batch = BatchEstimator(refining, covariances=False)
    refined = batch.run(recs)
    corr = station_corrections(batch.result, given, batch.station_covariances)
    assert set(corr) == {"0", "1"}
    sig = np.array(corr["0"]["do_sigma_mm"])
    # below the 5 cm prior in every axis (the frame as a whole is held by the priors alone)
    assert np.all((sig > 0.01) & (sig < 50.0))
    assert _rigid_error_mm(traj, fixed) > 4.0
    assert _rigid_error_mm(traj, refined) < 1.0
    # the stations' relative pose (the frame itself is only held by their priors)
    S0, S1 = (batch.result.atPose3(station_key(k)) for k in (0, 1))
    rel = S1.between(S0)
    true_rel = gtsam.Pose3(gtsam.Rot3(b.R.T @ a.R), b.R.T @ (a.origin_m - b.origin_m))
    given_err = np.linalg.norm(b.R.T @ (wrong_a.origin_m - a.origin_m))
    assert given_err == pytest.approx(0.03)
    assert np.linalg.norm(rel.translation() - true_rel.translation()) < 0.01  # given: 0.03
    assert np.linalg.norm(gtsam.Rot3.Logmap(rel.rotation().between(true_rel.rotation()))) < 3e-3


def test_the_simulated_lighthouse_agent_sweeps_each_station_at_its_rotor_rate():
    """Every turn of a station's rotor gives each plane's sweep (less the occluded share)
    stamped at the plane's crossing of the deck (the phase ``crossing_phase_rad`` gives),
    with the stated noise about Eq. (1) at the true pose; a deck turned over sees nothing."""
    from lumenpose.sensors.lighthouse import LH2_ROTOR_HZ, crossing_phase_rad
    from lumenpose.sensors.records import LighthouseSweep
    from lumenpose.sensors.scenario import preset, sensor_pose, simulate

    sc = simulate(preset("hover", "lighthouse", 4.0), seed=0)
    sweeps = [r for r in sc.records if isinstance(r, LighthouseSweep)]
    system = sc.lighthouse
    for bs, f in ((0, LH2_ROTOR_HZ[0]), (1, LH2_ROTOR_HZ[1])):
        mine = [r for r in sweeps if r.base_station == bs]
        assert len(mine) == pytest.approx(2 * f * 4.0 * 0.98, rel=0.05)
        # the rotor's phase at each crossing: whole turns apart, at this station's rate
        turns = [r.t_s * f - crossing_phase_rad(np.mean(r.angles_rad), r.sweeps[0]) / (2 * np.pi)
                 for r in mine]  # fmt: skip
        frac = (np.array(turns) - turns[0] + 0.5) % 1.0 - 0.5
        assert np.abs(frac).max() < 0.01
    res = np.concatenate([
        r.angles_rad - system.angles(r.base_station, *sensor_pose(sc.config, r.t_s),
                                     r.sensors, r.sweeps) for r in sweeps
    ])  # fmt: skip
    assert np.std(res) == pytest.approx(sweeps[0].sigma_rad, rel=0.05)
    R, p = sensor_pose(sc.config, 1.0)
    assert system.visible(0, R, p).all()
    assert not system.visible(0, R @ so3_exp(np.array([np.pi, 0.0, 0.0])), p).any()


def test_both_log_versions_read_to_the_same_records(tmp_path):
    """Version 1 stamps in ms (uint32), version 2 in us (uint64): both read to ``t_us``."""
    from lumenpose.sensors.usdlog import write_usd_log

    gyro = np.array([1.0, 2.0, 3.0], np.float32)
    events = {
        "imu": {"t_us": np.array([0, 2000, 4000]), "gyro.x": gyro},
        "lhAngle": {"t_us": np.array([1000, 3000]), "sensor": np.array([2, 3], np.uint8)},
    }
    for version in (1, 2):
        write_usd_log(tmp_path / f"v{version}", events, version)
        log = read_usd_log(tmp_path / f"v{version}")
        assert log.version == version and log.crc_ok and log.truncated_at is None
        assert list(log["imu"]["t_us"]) == [0, 2000, 4000] and list(log["imu"]["gyro.x"]) == [
            1,
            2,
            3,
        ]
        assert list(log["lhAngle"]["t_us"]) == [1000, 3000] and list(log["lhAngle"]["sensor"]) == [
            2,
            3,
        ]
    assert (tmp_path / "v1").stat().st_size < (tmp_path / "v2").stat().st_size  # 4-byte stamps


@pytest.mark.long  # suite time: 6 s; the dataset evaluation's path (make test-long)
def test_the_evaluation_of_a_simulated_log_finds_its_known_answer(tmp_path):
    """A simulated Lighthouse flight written as a dataset folder (a 100 Hz instantaneous
    IMU, the Crazyflie clock 1.1 % slow, the truth as the on-board estimate): the clock map
    finds the scale, the on-board estimate scores ~0, the EKF under 1 mm on every sample,
    its TUM file is on the log's own clock, and the report and the plots are written."""
    import json

    from lumenpose.sensors.bitcraze import FIRMWARE_IMU, write_simulated_flight
    from lumenpose.sensors.imu import INSTANTANEOUS
    from lumenpose.sensors.scenario import preset, simulate
    from lumenpose.transport.dataset import evaluate

    cfg = preset("walk", "lighthouse", 8.0, imu_rate_hz=100.0, imu_semantics=INSTANTANEOUS,
                 imu_errors=FIRMWARE_IMU)  # fmt: skip
    write_simulated_flight(simulate(cfg, 4), tmp_path / "d", scale=1.011)
    rep = evaluate(tmp_path / "d", 0, tmp_path / "out", ("ekf", "onboard"))
    assert rep["clock_scale"] == pytest.approx(1.011, abs=1e-3)  # a 300 Hz sample in 7 s
    onboard, ekf = rep["estimators"]["onboard"], rep["estimators"]["ekf"]
    assert onboard["all"]["mean_mm"] < 0.2  # the truth, at 100 Hz in float32
    for subset in ("dataset", "all"):
        assert ekf[subset]["mean_mm"] < 1.0 and ekf[subset]["coverage"] > 0.98
    assert set(ekf["innovations"]) == {"0", "1"}
    assert all(
        abs(s["mean_mrad"]) < 0.02 and s["rms_mrad"] < 0.15 for s in ekf["innovations"].values()
    )
    tum = np.loadtxt(tmp_path / "out" / "ekf.tum")
    assert tum[0, 0] < 0.5 and tum[-1, 0] == pytest.approx(8.0 / 1.011, abs=0.02)
    assert json.loads((tmp_path / "out" / "report.json").read_text()) == json.loads(json.dumps(rep))
    for png in ("trajectory.png", "errors.png", "innovations.png"):
        assert (tmp_path / "out" / png).stat().st_size > 10_000


@pytest.mark.long  # ~8 s of CPU: make test-long (make test stays in 4 min)
def test_smooth_takes_a_usd_log_and_says_where_a_damaged_one_ends(tmp_path, capsys):
    """``lumenpose smooth LOG`` on a Crazyflie log (a simulated flight written as one): the
    batch's TUM file on the log's clock is on the truth; cut short, the log still smooths,
    and one line on stderr names the byte where it was cut."""
    from lumenpose.sensors.bitcraze import FIRMWARE_IMU, write_simulated_flight
    from lumenpose.sensors.imu import INSTANTANEOUS
    from lumenpose.sensors.scenario import preset, simulate
    from lumenpose.transport.cli import main

    sc = simulate(preset("walk", "lighthouse", 6.0, imu_rate_hz=100.0,
                         imu_semantics=INSTANTANEOUS, imu_errors=FIRMWARE_IMU), 5)  # fmt: skip
    write_simulated_flight(sc, tmp_path, scale=1.0)
    assert main(["smooth", str(tmp_path / "log00"), "--out", str(tmp_path / "o"), "--no-plot"]) == 0
    tum = np.loadtxt(tmp_path / "o" / "log00_batch.tum")
    late = tum[tum[:, 0] > 1.0]
    err = [
        np.linalg.norm(p - sc.trajectory.pose(t)[1])
        for t, p in zip(late[:, 0], late[:, 1:4], strict=True)
    ]
    assert len(late) > 800 and max(err) < 1e-3
    data = (tmp_path / "log00").read_bytes()
    (tmp_path / "cut").write_bytes(data[: len(data) // 2 + 3])
    capsys.readouterr()
    args = ["smooth", str(tmp_path / "cut"), "--out", str(tmp_path / "o2"), "--no-plot",
            "--system-config", str(tmp_path / "system-config.yaml")]  # fmt: skip
    assert main(args) == 0
    err_lines = capsys.readouterr().err.strip().splitlines()
    assert len(err_lines) == 1 and "cut: damaged at byte" in err_lines[0]
    assert np.loadtxt(tmp_path / "o2" / "cut_batch.tum")[-1, 0] > 2.0


def test_a_crossing_beam_run_is_scored_at_its_fixes():
    """The dataset's subset of a crossing-beam run: the mocap samples within 5 ms of a fix
    whose beams missed by less than 0.1 - not an estimate interpolated across the gaps."""
    from lumenpose.fusion.mocap import dataset_mask

    fl, _, _ = _synthetic_flight()
    beams = np.zeros(3, [("t_us", "<u8"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                         ("delta", "<f4")])  # fmt: skip
    beams["t_us"], beams["delta"] = [2_000_000, 2_100_000, 3_000_000], [0.01, 0.5, 0.02]
    fl.log.events["lhCrossingBeam"] = beams
    t = np.array([1.5, 1.996, 2.004, 2.006, 2.1, 2.5, 2.999, 3.2])
    assert list(dataset_mask(fl, t)) == [False, True, True, False, False, False, True, False]


@needs_data
def test_the_on_board_crossing_beam_fixes_score_the_datasets_own_figures():
    """The dataset's procedure reproduced on its crossing-beam runs: 27.0 and 23.8 mm."""
    from lumenpose.fusion.mocap import onboard_estimate, score
    from lumenpose.sensors.bitcraze import load_flight

    for nn, mean_mm in ((0, 27.0), (1, 23.8)):
        fl = load_flight(DATA / "lh2_crossingBeam_move", nn)
        assert score(fl, *onboard_estimate(fl), "dataset")["mean_mm"] == pytest.approx(
            mean_mm, abs=0.3
        )


@pytest.mark.long  # suite time: 6 s; the station factor's rows stay in make test
def test_the_ekf_refines_a_misplaced_station_as_the_batch_does():
    """Station 0 given 30 mm and 10 mrad off: the EKF taking it as given is distorted
    (> 4 mm after a rigid fit), the EKF with the stations' 12 states (prior 5 cm, 20 mrad)
    is under 1.5 mm, and reports each station with its covariance. Fails without the
    station columns or their rows."""
    import dataclasses

    from lumenpose.fusion.config import FusionConfig
    from lumenpose.fusion.ekf import EkfEstimator
    from lumenpose.sensors.imu import INSTANTANEOUS, ImuSpec
    from lumenpose.sensors.lighthouse import LighthouseSystem

    a = BaseStation(np.array([-2.0, -1.5, 2.6]), so3_exp(np.array([0.0, 0.5, 0.6])))
    b = BaseStation(np.array([2.0, -1.8, 2.6]), so3_exp(np.array([0.0, 0.5, 2.4])))
    recs, traj = _simulated_flight(LighthouseSystem({0: a, 1: b}), 8.0, seed=3)
    wrong_a = BaseStation(a.origin_m + [0.03, 0.0, 0.0], a.R @ so3_exp(np.array([0.0, 0.0, 0.01])))
    given = LighthouseSystem({0: wrong_a, 1: b})
    cfg = FusionConfig(layout=given.layout(), imu=ImuSpec.bmi088(), sensors=_deck(given),
                       imu_semantics=INSTANTANEOUS, imu_gap_s=0.1)  # fmt: skip

    fixed = EkfEstimator(cfg)
    assert _rigid_error_mm(traj, fixed.run(recs)) > 4.0 and fixed.stations == {}
    ekf = EkfEstimator(dataclasses.replace(cfg, station_sigma_m=0.05, station_sigma_rad=0.02))
    assert _rigid_error_mm(traj, ekf.run(recs)) < 1.5
    assert set(ekf.stations) == {0, 1} and ekf.P.shape == (27, 27)
    st, P = ekf.stations[0]
    sig = np.sqrt(np.diag(P))
    assert np.all(sig[:3] < 0.02) and np.all(sig[3:] < 0.05)  # below the priors
    assert np.linalg.norm(st.origin_m - wrong_a.origin_m) > 0.005  # it moved


@pytest.mark.long  # a Gauss-Newton batch of ~9 s: make test-long
def test_the_batch_refines_a_sweeps_tilt_and_phase():
    """Station 0's sweep 1 plane tilted 4 mrad and its phase 3 mrad off what the readings
    are corrected for: the batch refining the stations alone is bent by it (> 0.5 mm after
    a rigid fit), with each sweep's phase and tilt refined too (prior 10 mrad) it finds
    them within 1 mrad, reports them with sigmas, and the trajectory is under 0.3 mm."""
    import dataclasses

    from lumenpose.fusion.config import FusionConfig
    from lumenpose.fusion.graph import BatchEstimator
    from lumenpose.sensors.imu import INSTANTANEOUS, ImuSpec
    from lumenpose.sensors.lighthouse import LighthouseSystem
    from lumenpose.sensors.records import LighthouseSweep
    from lumenpose.transport.dataset import station_corrections

    a = BaseStation(np.array([-2.0, -1.5, 2.6]), so3_exp(np.array([0.0, 0.5, 0.6])))
    b = BaseStation(np.array([2.0, -1.8, 2.6]), so3_exp(np.array([0.0, 0.5, 2.4])))
    system = LighthouseSystem({0: a, 1: b})
    recs, traj = _simulated_flight(system, 8.0, seed=4)
    rng = np.random.default_rng(5)
    for i, r in enumerate(recs):  # station 0, sweep 1: the plane as it truly is
        if isinstance(r, LighthouseSweep) and r.base_station == 0 and r.sweeps[0] == 1:
            R, p = traj.pose(r.t_s)
            s = a.in_station(p + DECK_SENSORS_M[r.sensors] @ R.T)
            ang = sweep_angle(s, r.sweeps, 0.004) + 0.003 + rng.normal(0.0, 1e-4, len(s))
            recs[i] = dataclasses.replace(r, angles_rad=ang)
    cfg = FusionConfig(layout=system.layout(), imu=ImuSpec.bmi088(), sensors=_deck(system),
                       imu_semantics=INSTANTANEOUS, imu_gap_s=0.1, station_sigma_m=0.05,
                       station_sigma_rad=0.02)  # fmt: skip

    assert _rigid_error_mm(traj, BatchEstimator(cfg, covariances=False).run(recs)) > 0.5
    batch = BatchEstimator(dataclasses.replace(cfg, sweep_sigma_rad=0.01), covariances=False)
    assert _rigid_error_mm(traj, batch.run(recs)) < 0.3
    corr = station_corrections(batch.result, system, batch.station_covariances)["0"]
    # a phase common to both sweeps is the station's yaw: the difference is what is seen
    assert corr["dphase_mrad"][1] - corr["dphase_mrad"][0] == pytest.approx(3.0, abs=1.0)
    assert corr["dtilt_mrad"][1] - corr["dtilt_mrad"][0] == pytest.approx(4.0, abs=1.0)
    assert all(0.0 < s < 10.0 for s in corr["dtilt_sigma_mrad"] + corr["dphase_sigma_mrad"])


@pytest.mark.long  # ~6 s of CPU: make test-long (make test stays in 4 min)
def test_the_lever_arm_to_the_markers_is_fitted_with_its_sigma(tmp_path):
    """Mocap markers 10, -20, 30 mm off the deck (body frame): the EKF's lever-arm fit
    finds them within 2 mm (and within 3 of its sigmas), each sigma under 2 mm, and its
    errors after the fit are under half the rigid fit's (10.8 mm: the markers swing)."""
    from lumenpose.sensors.bitcraze import FIRMWARE_IMU, write_simulated_flight
    from lumenpose.sensors.imu import INSTANTANEOUS
    from lumenpose.sensors.scenario import preset, simulate
    from lumenpose.transport.dataset import evaluate

    cfg = preset("flight", "lighthouse", 8.0, imu_rate_hz=100.0, imu_semantics=INSTANTANEOUS,
                 imu_errors=FIRMWARE_IMU)  # fmt: skip
    write_simulated_flight(simulate(cfg, 7), tmp_path / "d", markers_m=(0.01, -0.02, 0.03))
    rep = evaluate(tmp_path / "d", 0, tmp_path / "out", ("ekf",), plot=False, lever=True)
    ekf = rep["estimators"]["ekf"]
    lever = ekf["lever_arm"]
    off = np.abs(np.array(lever["l_mm"]) - [10.0, -20.0, 30.0])
    assert np.all(off < 2.0) and np.all(off < 3.0 * np.array(lever["sigma_mm"]))
    assert all(0.0 < s < 2.0 for s in lever["sigma_mm"])
    assert lever["mean_mm"] < 0.5 * ekf["all"]["mean_mm"]


def test_log_records_group_a_burst_by_station_and_drop_stale_repeats():
    """A crossing-beam run logs both stations' angles in one interleaved burst whenever
    either is processed, the other's again as it was: each station's rotation is one
    record per sweep, and a rotation repeating its station's previous one is dropped."""
    from lumenpose.sensors.bitcraze import log_records
    from lumenpose.sensors.usdlog import UsdLog

    ff = np.zeros(3, [("t_us", "<u8")] + [(f"{q}.{ax}", "<f4") for q in ("gyro", "acc")
                                            for ax in "xyz"])  # fmt: skip
    ff["t_us"], ff["acc.z"] = [0, 10_000, 20_000], 1.0
    ev = np.zeros(16, [("t_us", "<u8"), ("sensor", "u1"), ("basestation", "u1"),
                       ("sweep", "u1"), ("correctedAngle", "<f4")])  # fmt: skip
    # burst 1 (t = 1 ms): station 0 alone; burst 2 (t = 21 ms): station 0 again as it was,
    # interleaved with station 1's new rotation
    rows = [
        (1000, 0, 0, 0, 0.1), (1009, 0, 0, 1, -0.2), (1018, 1, 0, 0, 0.11), (1027, 1, 0, 1, -0.21),
        (21000, 0, 0, 0, 0.1), (21009, 0, 0, 1, -0.2), (21018, 0, 1, 0, 0.3),
        (21027, 0, 1, 1, 0.05),
        (21036, 1, 0, 0, 0.11), (21045, 1, 0, 1, -0.21), (21054, 1, 1, 0, 0.31),
        (21063, 1, 1, 1, 0.06), (41000, 0, 0, 0, 0.12), (41009, 0, 0, 1, -0.19),
        (41018, 1, 0, 0, 0.13), (41027, 1, 0, 1, -0.18),
    ]  # fmt: skip
    for k, r in enumerate(rows):
        ev[k] = r
    recs = log_records(UsdLog("x", 2, {"fixedFrequency": ff, "lhAngle": ev}))
    sweeps = [r for r in recs if isinstance(r, LighthouseSweep)]
    assert recs.stale == 1
    # station 0: bursts 1 and 3 (burst 2's copy dropped); station 1: burst 2; 2 sweeps each
    assert sorted((r.base_station, len(r.sensors)) for r in sweeps) == [(0, 2)] * 4 + [(1, 2)] * 2
    assert all(set(r.sensors) == {0, 1} for r in sweeps)


@pytest.mark.long  # ~6 s of CPU: make test-long (make test stays in 4 min)
def test_the_calibrated_batch_reports_each_sweeps_correction_with_its_sigma(tmp_path):
    """``batch_calibrated`` on a simulated log whose stations and sweeps are as configured:
    each station's and each sweep's phase and tilt correction is reported with its sigma,
    and each is zero within three of them; the command offers every estimator there is."""
    from lumenpose.sensors.bitcraze import FIRMWARE_IMU, write_simulated_flight
    from lumenpose.sensors.imu import INSTANTANEOUS
    from lumenpose.sensors.scenario import preset, simulate
    from lumenpose.transport.cli import build_parser
    from lumenpose.transport.dataset import ESTIMATORS, evaluate

    cfg = preset("walk", "lighthouse", 4.0, imu_rate_hz=100.0, imu_semantics=INSTANTANEOUS,
                 imu_errors=FIRMWARE_IMU)  # fmt: skip
    write_simulated_flight(simulate(cfg, 3), tmp_path / "d", scale=1.0)
    rep = evaluate(tmp_path / "d", 0, tmp_path / "out", ("batch_calibrated",), plot=False)
    r = rep["estimators"]["batch_calibrated"]
    assert r["all"]["mean_mm"] < 1.0
    for st in r["stations"].values():
        for value in ("dphase_mrad", "dtilt_mrad", "do_mm"):
            sigma = value.replace("_mrad", "_sigma_mrad").replace("_mm", "_sigma_mm")
            v, s = np.array(st[value]), np.array(st[sigma])
            assert np.all(s > 0) and np.all(np.abs(v) < 3 * s + 1e-3), (value, v, s)
    args = build_parser().parse_args(["dataset", "bitcraze", "x", "--estimators", *ESTIMATORS])
    assert tuple(args.estimators) == ESTIMATORS
