"""The simulator: exact trajectories, IMU synthesis, LED schedules (never imports fusion)."""

import numpy as np
import pytest

from lumenpose.sensors.errors import InputError
from lumenpose.sensors.frames import so3_log
from lumenpose.sensors.imu import G_WORLD, ImuErrors, ImuSpec, synthesize_imu
from lumenpose.sensors.records import CcdDetection, ImuSample, PsdObservation
from lumenpose.sensors.scenario import preset, simulate
from lumenpose.sensors.trajectory import SplineTrajectory, aggressive_flight, figure_eight, hover

TRAJS = {
    "hover": hover((2.5, 2.5, 1.0), 10.0),
    "walk": figure_eight((2.5, 2.5, 1.0), 0.5, duration_s=10.0),
    "flight": aggressive_flight((2.5, 2.5, 1.0), duration_s=10.0),
    "spline": SplineTrajectory(
        [0, 2, 5],
        [[0.5, 0.5, 0.5], [2.4, 1.2, 0.6], [2.9, 2.3, 1.2]],
        np.deg2rad([[0, 0, -25], [30, -5, -45], [16, 27, 90]]),
    ),
}


@pytest.mark.parametrize("name", list(TRAJS))
def test_trajectory_derivatives_are_exact(name):
    tr = TRAJS[name]
    h = 1e-5
    for t in (0.5, 1.7, 3.3, 4.1):
        s, sp, sm = tr.state(t), tr.state(t + h), tr.state(t - h)
        assert np.allclose((sp.p_m - sm.p_m) / (2 * h), s.v_m_s, atol=1e-7)
        assert np.allclose((sp.v_m_s - sm.v_m_s) / (2 * h), s.a_m_s2, atol=1e-5)
        w = so3_log(sm.R.T @ sp.R) / (2 * h)  # body rate from R^T dR/dt
        assert np.allclose(w, s.omega_body_rad_s, atol=1e-6)


def test_flight_preset_reaches_its_speed_and_yaw_rate():
    tr = TRAJS["flight"]
    ts = np.arange(3.5, 10.0, 0.01)
    speed = np.array([np.linalg.norm(tr.state(t).v_m_s) for t in ts])
    rate = np.array([np.linalg.norm(tr.state(t).omega_body_rad_s) for t in ts])
    assert np.sqrt(np.mean(speed**2)) == pytest.approx(2.0, rel=0.1)
    assert np.rad2deg(rate.max()) == pytest.approx(200.0, rel=0.15)
    assert np.linalg.norm(tr.state(0.0).v_m_s) == 0.0  # starts at rest (3 s ramp)


def _dead_reckon(samples, R, p, v):
    for s, prev in zip(samples[1:], samples[:-1], strict=False):
        dt = s.t_s - prev.t_s
        a = R @ s.accel_m_s2 + G_WORLD
        p = p + v * dt + 0.5 * a * dt * dt
        v = v + a * dt
        w = s.gyro_rad_s * dt
        th = np.linalg.norm(w)
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        R = R @ (np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K)
    return R, p, v


def test_noise_free_imu_integrates_back_to_the_truth():
    tr = TRAJS["flight"]
    imu = synthesize_imu(tr, ImuSpec.ideal(), 1000.0, 5.0, np.random.default_rng(0))
    s0 = tr.state(imu.t_s[0])
    R, p, v = _dead_reckon(imu.samples, s0.R, s0.p_m, s0.v_m_s)
    s1 = tr.state(imu.t_s[-1])
    assert np.linalg.norm(p - s1.p_m) < 1e-4  # 5 s of a 2 m/s, 200 deg/s flight
    assert np.linalg.norm(v - s1.v_m_s) < 1e-9 * 1e6
    assert np.linalg.norm(so3_log(s1.R.T @ R)) < 1e-9


@pytest.mark.parametrize("factor", [1.0, 5.0])
def test_imu_white_noise_matches_its_density(factor):
    """The white noise is the datasheet's density, or ``noise_factor`` times it."""
    spec = ImuSpec.bmi088()
    spec = type(spec)(spec.gyro_noise_rad_s_rthz, spec.accel_noise_m_s2_rthz, 0.0, 0.0)
    tr = TRAJS["hover"]
    rng = np.random.default_rng(1)
    noisy = synthesize_imu(tr, spec, 500.0, 8.0, rng, errors=ImuErrors(noise_factor=factor))
    clean = synthesize_imu(tr, ImuSpec.ideal(), 500.0, 8.0, rng)
    g = np.array(
        [a.gyro_rad_s - b.gyro_rad_s for a, b in zip(noisy.samples, clean.samples, strict=True)]
    )
    f = np.array(
        [a.accel_m_s2 - b.accel_m_s2 for a, b in zip(noisy.samples, clean.samples, strict=True)]
    )
    sg, sa = factor * spec.gyro_noise_rad_s_rthz, factor * spec.accel_noise_m_s2_rthz
    assert g.std() == pytest.approx(sg * np.sqrt(500.0), rel=0.03)
    assert f.std() == pytest.approx(sa * np.sqrt(500.0), rel=0.03)


@pytest.mark.parametrize("factor", [0.0, -1.0, float("nan"), float("inf")])
def test_a_noise_factor_that_is_no_positive_number_is_refused(factor):
    with pytest.raises(InputError, match="noise_factor"):
        ImuErrors(noise_factor=factor)


def test_ccd_schedule_flashes_one_anchor_per_slot_and_only_anchors_in_view():
    sc = simulate(preset("walk", "ccd", 3.0), seed=2)
    dets = [r for r in sc.records if isinstance(r, CcdDetection)]
    slot = sc.config.ccd.slot_s
    slots = np.round(np.array([d.t_s for d in dets]) / slot - 0.5).astype(int)
    assert len(set(slots.tolist())) == len(dets)  # never two anchors at once
    assert all(sc.layout.ids[s % 36] == d.anchor_id for s, d in zip(slots, dets, strict=True))
    assert all(d.valid.any() for d in dets)
    assert 100 < len(dets) / 3.0 < 300  # detections per second
    assert [r.t_s for r in sc.records] == sorted(r.t_s for r in sc.records)


def test_psd_sequential_schedule_sees_one_emitter_per_window():
    sc = simulate(
        preset("walk", "psd", 2.0, psd=preset("walk", "psd").psd.__class__(mode="sequential")),
        seed=3,
    )
    obs = [r for r in sc.records if isinstance(r, PsdObservation)]
    assert obs and all(len(o.emitter_ids) == 1 for o in obs)
    assert {int(o.emitter_ids[0]) for o in obs} == {1, 2, 3, 4}
    sigma = np.sqrt(np.array([o.covariances_m2[0, 0, 0] for o in obs]))
    assert 3e-6 < np.median(sigma) < 8e-6  # 6.9 um at 2.478 m, ~2 m here


def test_records_refuse_bad_values():
    from lumenpose.sensors.errors import InputError

    with pytest.raises(InputError, match="non-finite"):
        ImuSample(0.0, [0, np.nan, 0], [0, 0, 9.81])
    with pytest.raises(InputError, match=r"shape \(3,\)"):
        ImuSample(0.0, [0, 0], [0, 0, 9.81])
    with pytest.raises(InputError, match="infinite"):
        CcdDetection(0.0, 1, [np.inf, 0, 0, 0])
    with pytest.raises(InputError, match="sigma_m"):
        CcdDetection(0.0, 1, [0.07, 0, 0, 0], sigma_m=-1.0)
    with pytest.raises(InputError, match="positive definite"):
        PsdObservation(0.0, [1], [[0, 0]], [[[1e-12, 0], [0, -1e-12]]])
    with pytest.raises(InputError, match="t_s"):
        ImuSample(float("nan"), [0, 0, 0], [0, 0, 9.81])
