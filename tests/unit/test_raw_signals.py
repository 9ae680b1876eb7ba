"""Raw signals: CCD line images -> readings, PSD anode streams -> impact points."""

import numpy as np
import pytest

from lumenpose.sensors.ccd_line import (
    NO_SPOT,
    OK,
    SATURATED,
    TWO_SPOTS,
    Exposure,
    LineSensorSpec,
    detect_spots,
    expected_electrons,
    simulate_lines,
    spot_crb_m,
)
from lumenpose.sensors.errors import InputError
from lumenpose.sensors.psd import anode_split
from lumenpose.sensors.psd_signal import (
    AdcSpec,
    Demodulator,
    FrequencyCollisionError,
    PsdNoise,
    calibrate_gains,
    received_amplitude_v,
    simulate_anodes,
)

SPEC = LineSensorSpec()
FREQS = (6000.0, 8000.0, 10000.0, 14000.0)


def test_tcd1304_default_geometry_covers_the_papers_range():
    c = SPEC.pixel_centres_m()
    assert len(c) == 3648 and SPEC.pitch_m == 8e-6
    assert c[0] > 0.060 and c[-1] < 0.090 and abs(c.mean() - 0.075) < 1e-9


@pytest.mark.parametrize("method", ["centroid", "gaussian"])
def test_centre_is_unbiased_on_symmetric_spots(method):
    # noise-free symmetric (Gaussian) spots at many sub-pixel phases, no quantisation
    x0 = 1800.0 + np.linspace(0, 1, 41)
    mu = expected_electrons(SPEC, x0, 2e5, 2.0, 0.0)
    lines = mu / SPEC.gain_e_per_adu + SPEC.offset_adu  # float lines: no ADC rounding
    r = detect_spots(lines, SPEC, method)
    err_px = SPEC.reading_to_pixel(r.reading_m) - x0
    assert np.all(r.status == OK)
    assert np.abs(err_px).max() < (0.002 if method == "centroid" else 0.01)


def test_centroid_precision_tracks_its_prediction_and_the_crb():
    rng = np.random.default_rng(0)
    truth = rng.uniform(0.065, 0.085, 1500)
    ex = Exposure()
    res = detect_spots(
        simulate_lines(SPEC, truth, ex.spot_e, rng, ex.lsf_sigma_px, ex.background_e), SPEC
    )
    err = res.reading_m - truth
    sigma = np.std(err)
    assert abs(np.mean(err)) < 4 * sigma / np.sqrt(len(err))  # unbiased
    assert sigma == pytest.approx(np.median(res.sigma_m), rel=0.2)
    crb = spot_crb_m(SPEC, 0.075, ex.spot_e, ex.lsf_sigma_px, ex.background_e)
    assert crb < sigma < 2.5 * crb
    assert 0.3e-6 < sigma < 0.8e-6  # the default lands near 0.5 um


def test_failure_modes_are_reported_never_a_made_up_reading():
    rng = np.random.default_rng(1)
    none = simulate_lines(SPEC, [np.nan], 0.0, rng)
    a = simulate_lines(SPEC, [0.070], 2e4, rng).astype(float)
    b = simulate_lines(SPEC, [0.080], 2e4, rng).astype(float)
    two = np.clip(a + b - SPEC.offset_adu - 1000 / SPEC.gain_e_per_adu, 0, SPEC.adc_max)
    sat = simulate_lines(SPEC, [0.075], 5e6, rng)
    res = detect_spots(np.vstack([none, two, sat]), SPEC)
    assert res.status.tolist() == [NO_SPOT, TWO_SPOTS, SATURATED]
    assert np.isnan(res.reading_m).all() and res.names() == ["no_spot", "two_spots", "saturated"]
    with pytest.raises(InputError, match="3648"):
        detect_spots(np.zeros((2, 100)), SPEC)
    with pytest.raises(InputError, match="method"):
        detect_spots(none, SPEC, "median")


def _stream(rng, seconds=1.0, gains=None, noise=None, impacts=None):
    noise = PsdNoise() if noise is None else noise
    imp = (
        np.array([[1e-3, -5e-4], [-2e-3, 1e-3], [5e-4, 2.5e-3], [-1e-3, -2e-3]])
        if impacts is None
        else impacts
    )
    amp = np.full(len(imp), received_amplitude_v(2.478))
    v, g = simulate_anodes(imp, amp, FREQS[: len(imp)], seconds, rng, noise=noise, gains=gains)
    return v, g, imp, amp


def test_demodulator_recovers_amplitudes_to_the_theoretical_precision():
    rng = np.random.default_rng(2)
    v, _, imp, amp = _stream(rng, 2.0)
    d = Demodulator(FREQS)
    assert d.window == "rect"  # all four on the 100 Hz grid of a 10 ms window
    A = d.amplitudes(v)  # (W, K, 4)
    expected = amp[:, None] * anode_split(imp)
    err = A - expected[None]
    sigma_theory = PsdNoise().white_v_rthz * np.sqrt(AdcSpec().fs_hz / 2) * d._noise_gain
    assert np.abs(err.mean(axis=0)).max() < 5 * sigma_theory / np.sqrt(len(A))
    assert err.std() == pytest.approx(sigma_theory, rel=0.1)
    r = d.process(v)
    assert np.median(r.sigma_amp_v) == pytest.approx(sigma_theory, rel=0.1)
    # the impact covariance from the SNR matches the scatter
    emp = np.cov((r.impacts_m[:, 0] - imp[0]).T)
    pred = r.covariances_m2[:, 0].mean(axis=0)
    assert np.trace(emp) == pytest.approx(np.trace(pred), rel=0.25)


def test_gain_calibration_removes_injected_gain_errors():
    rng = np.random.default_rng(3)
    gains = np.array([1.04, 0.97, 1.02, 0.95])
    cal_v, _ = simulate_anodes(
        np.zeros((1, 2)),
        [1.0],
        [1000.0],
        0.5,
        rng,
        gains=gains,
        noise=PsdNoise(ambient_dc_v=0, mains_100hz_v=0),
    )
    cal_v = cal_v / anode_split(np.zeros((1, 2)))[0] / 4  # equal test tone on every channel
    g_est = calibrate_gains(cal_v, 1000.0)
    assert np.allclose(g_est, gains / gains.mean(), atol=2e-4)
    v, _, imp, _ = _stream(rng, 1.0, gains=gains)
    raw = Demodulator(FREQS).process(v).impacts_m.mean(axis=0)
    fixed = Demodulator(FREQS, gains=g_est).process(v).impacts_m.mean(axis=0)
    assert np.abs(raw - imp).max() > 50e-6  # gain errors bias the impact by tens of um
    assert np.abs(fixed - imp).max() < 3e-6


def test_colliding_or_off_grid_frequencies_are_refused():
    with pytest.raises(FrequencyCollisionError, match="50 Hz apart"):
        Demodulator([6000.0, 6050.0], window_s=0.01, window="rect")
    with pytest.raises(FrequencyCollisionError, match="resolves 200 Hz"):
        Demodulator([6000.0, 6150.0], window_s=0.01, window="hann")
    with pytest.raises(FrequencyCollisionError, match="grid"):
        Demodulator([6030.0, 8000.0], window_s=0.01, window="rect")
    assert Demodulator([6030.0, 8000.0], window_s=0.01).window == "hann"  # automatic choice
    with pytest.raises(InputError, match="non-finite"):
        Demodulator(FREQS).process(np.full((1000, 4), np.nan))
    with pytest.raises(InputError, match=r"\(N, 4\)"):
        Demodulator(FREQS).process(np.zeros((1000, 3)))


def test_receiver_simulation_through_the_lens_recovers_the_impact_points():
    from lumenpose.sensors.frames import rot_z
    from lumenpose.sensors.layouts import psd_paper_emitters
    from lumenpose.sensors.psd import PsdCamera
    from lumenpose.sensors.psd_signal import simulate_receiver

    cam = PsdCamera(k1=-0.05)
    E = psd_paper_emitters()
    R, t = rot_z(0.4), np.array([3.75, 4.85, 2.274 - 2.478])
    rng = np.random.default_rng(5)
    v, _, seen, imp = simulate_receiver(cam, R, t, E, FREQS, 1.0, rng)
    assert seen.sum() >= 3
    r = Demodulator(np.array(FREQS)[seen]).process(v)
    est = r.impacts_m.mean(axis=0)
    assert np.abs(est - imp[seen]).max() < 3e-6  # 100 windows of ~7 um noise
    assert np.allclose(cam.undistort(est), cam.project((E[seen] - t) @ R), atol=3e-6)
