"""PSD anode streams: simulation and the front-end of seed 001's Figure 2 pipeline.

Simulation (:func:`simulate_anodes`): four anode voltages ``[X1, X2, Y1, Y2]`` sampled at
``fs_hz`` (50 kS/s) with a 20-bit ADC over +-``full_scale_v``. Emitter ``k`` is intensity
modulated at ``f_k`` (6, 8, 10, 14 kHz); its photocurrent amplitude is ``a_k`` (set by the
caller from 1/d^2 and Lambertian emission, :func:`received_amplitude_v`) and splits over the
anodes by the tetra-lateral model (``lumenpose.sensors.psd.anode_split``), optionally with a
pin-cushion edge non-linearity. Each anode has its own transimpedance gain error; the
recording adds white noise, 1/f noise, an ambient DC level and 100 Hz mains flicker.

Front-end (:class:`Demodulator`): per-emitter I/Q demodulation over an integration window
``T``: ``A_k = (2/sum w) |sum_n w_n v_n exp(-j 2 pi f_k n / fs)|``. Choice of window: when
every ``f_k`` and 100 Hz are integer multiples of ``1/T`` (10 ms: 100 Hz grid; the
paper's 6/8/10/14 kHz and mains harmonics all sit on it) a rectangular window makes the
emitters and the flicker exactly orthogonal and gives the lowest noise; otherwise a Hann
window (sidelobes -31 dB, main lobe +-2/T) is used. Frequencies closer than the window's
resolution (1/T rectangular, 2/T Hann), or off the grid for a rectangular window, are
refused. Amplitude noise: ``sigma_A = sigma_v sqrt(2 sum w^2) / sum w`` (white noise
``sigma_v`` per sample), propagated through Eqs. (1)-(2) to the impact covariance.

Gain calibration (seed 001 ref. [24], electrical calibration): a recording in which the same
test current drives all four channels gives each channel's relative gain
(:func:`calibrate_gains`); dividing the anode amplitudes by it removes the tolerance and
drift of the amplifiers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .psd import anode_split, impact_from_anodes, impact_from_anodes_jacobian


class FrequencyCollisionError(InputError):
    """Two emitter frequencies cannot be separated in the integration window."""


@dataclass(frozen=True)
class AdcSpec:
    fs_hz: float = 50_000.0
    bits: int = 20
    full_scale_v: float = 10.0  # +- range

    @property
    def lsb_v(self) -> float:
        return 2 * self.full_scale_v / 2**self.bits


@dataclass(frozen=True)
class PsdNoise:
    white_v_rthz: float = 5.6e-6  # per anode, V/sqrt(Hz); tuned: 5.9 mm (2 sigma) at 10 ms
    flicker_v_rthz_at_1hz: float = 0.0  # 1/f noise density at 1 Hz
    ambient_dc_v: float = 0.05
    mains_100hz_v: float = 0.02
    gain_sigma: float = 0.0  # per-anode transimpedance gain error (relative)
    pincushion: float = 0.0  # edge non-linearity coefficient (normalised coordinates)


def received_amplitude_v(
    distance_m: float,
    cos_emission: float = 1.0,
    cos_incidence: float = 1.0,
    amplitude_at_1m_v: float = 0.5,
) -> float:
    """AC photo-voltage amplitude of one emitter: 1/d^2, Lambertian emitter, incidence."""
    return amplitude_at_1m_v * cos_emission * cos_incidence / distance_m**2


def pincushion(impact_m, size_m: float = 9e-3, k: float = 0.0) -> np.ndarray:
    """Apparent position on a tetra-lateral PSD: ``u' = u (1 + k v^2)``, ``v' = v (1 + k u^2)``
    in coordinates normalised to the half-size (k = 0: ideal)."""
    m = np.atleast_2d(np.asarray(impact_m, dtype=float))
    u, v = 2 * m[:, 0] / size_m, 2 * m[:, 1] / size_m
    return np.column_stack([u * (1 + k * v * v), v * (1 + k * u * u)]) * size_m / 2


def simulate_anodes(
    impacts_m,
    amplitudes_v,
    freqs_hz,
    duration_s: float,
    rng: np.random.Generator,
    adc: AdcSpec = AdcSpec(),
    noise: PsdNoise = PsdNoise(),
    gains=None,
    phases_rad=None,
    size_m: float = 9e-3,
) -> tuple[np.ndarray, np.ndarray]:
    """Samples (N, 4) volts of the anodes ``[X1, X2, Y1, Y2]`` and the gains used (4,).

    ``impacts_m`` (K, 2) fixed impact points (static receiver), ``amplitudes_v`` (K,).
    """
    M = np.atleast_2d(np.asarray(impacts_m, dtype=float))
    a = np.atleast_1d(np.asarray(amplitudes_v, dtype=float))
    f = np.atleast_1d(np.asarray(freqs_hz, dtype=float))
    if not (len(M) == len(a) == len(f)):
        raise InputError("impacts, amplitudes and frequencies need one entry per emitter")
    n = int(round(duration_s * adc.fs_hz))
    t = np.arange(n) / adc.fs_hz
    ph = rng.uniform(0, 2 * np.pi, len(f)) if phases_rad is None else np.asarray(phases_rad)
    g = (1.0 + rng.normal(0.0, noise.gain_sigma, 4)) if gains is None else np.asarray(gains)
    split = anode_split(pincushion(M, size_m, noise.pincushion), size_m, size_m)  # (K, 4)
    carrier = np.sin(2 * np.pi * f[None, :] * t[:, None] + ph[None, :])  # (N, K)
    v = (carrier * a[None, :]) @ split  # (N, 4)
    v += noise.ambient_dc_v * (1 + 0.2 * np.arange(4))[None, :] / 4
    v += noise.mains_100hz_v * np.sin(2 * np.pi * 100.0 * t)[:, None] / 4
    v += rng.normal(0.0, noise.white_v_rthz * np.sqrt(adc.fs_hz / 2), (n, 4))
    if noise.flicker_v_rthz_at_1hz > 0:
        v += _pink(n, adc.fs_hz, noise.flicker_v_rthz_at_1hz, rng)
    v *= g[None, :]
    q = np.clip(np.round(v / adc.lsb_v), -(2 ** (adc.bits - 1)), 2 ** (adc.bits - 1) - 1)
    return q * adc.lsb_v, g


def _pink(n: int, fs: float, density_at_1hz: float, rng) -> np.ndarray:
    """1/f noise (n, 4): one-sided PSD ``density^2 / f`` (V^2/Hz), by spectral shaping:
    ``X_k = sqrt(S(f_k) fs n / 2) (a + j b) / sqrt(2)``, ``x = irfft(X)``."""
    fr = np.fft.rfftfreq(n, 1 / fs)
    S = np.zeros_like(fr)
    S[1:] = density_at_1hz**2 / fr[1:]
    X = (rng.normal(size=(len(fr), 4)) + 1j * rng.normal(size=(len(fr), 4))) / np.sqrt(2)
    X *= np.sqrt(S * fs * n / 2)[:, None]
    return np.fft.irfft(X, n, axis=0)


def check_frequencies(freqs_hz, window_s: float, window: str) -> None:
    """Refuse emitter frequencies that the window cannot separate (see module docstring)."""
    f = np.sort(np.asarray(freqs_hz, dtype=float))
    res = (1.0 if window == "rect" else 2.0) / window_s
    if len(f) > 1 and np.min(np.diff(f)) < res - 1e-9:
        i = int(np.argmin(np.diff(f)))
        raise FrequencyCollisionError(
            f"emitters at {f[i]:g} Hz and {f[i + 1]:g} Hz are {f[i + 1] - f[i]:g} Hz apart; "
            f"a {window_s * 1e3:g} ms {window} window resolves {res:g} Hz"
        )
    if window == "rect":
        cycles = f * window_s
        if np.any(np.abs(cycles - np.round(cycles)) > 1e-6):
            raise FrequencyCollisionError(
                f"a rectangular window needs every frequency on the 1/T = {1 / window_s:g} Hz grid"
            )


@dataclass
class DemodResult:
    t_s: np.ndarray  # (W,) window centres
    amplitudes_v: np.ndarray  # (W, K, 4)
    sigma_amp_v: np.ndarray  # (W, 4) per anode, from the residual noise
    impacts_m: np.ndarray  # (W, K, 2)
    covariances_m2: np.ndarray  # (W, K, 2, 2)


class Demodulator:
    """Per-emitter I/Q demodulation of anode streams into impact points with covariances."""

    def __init__(
        self,
        freqs_hz,
        fs_hz: float = 50_000.0,
        window_s: float = 0.01,
        window: str | None = None,
        gains=None,
        size_m: float = 9e-3,
    ):
        self.freqs = np.asarray(freqs_hz, dtype=float)
        self.fs = float(fs_hz)
        self.n = int(round(window_s * fs_hz))
        if self.n < 8:
            raise InputError(f"window of {window_s} s holds fewer than 8 samples")
        self.window_s = self.n / self.fs
        if window is None:
            on_grid = np.all(
                np.abs(self.freqs * self.window_s - np.round(self.freqs * self.window_s)) < 1e-6
            )
            window = "rect" if on_grid else "hann"
        if window not in ("rect", "hann"):
            raise InputError(f"window must be 'rect' or 'hann', got {window!r}")
        check_frequencies(self.freqs, self.window_s, window)
        self.window = window
        w = np.ones(self.n) if window == "rect" else np.hanning(self.n)
        k = np.arange(self.n)
        ref = np.exp(-2j * np.pi * self.freqs[None, :] * k[:, None] / self.fs)  # (n, K)
        self._ref = (w[:, None] * ref) * (2.0 / w.sum())
        self._noise_gain = np.sqrt(2 * np.sum(w**2)) / w.sum()
        self.gains = np.ones(4) if gains is None else np.asarray(gains, dtype=float)
        self.size_m = size_m
        cols = [np.ones(self.n)]
        for f in (*self.freqs, 100.0, 200.0):
            cols += [np.cos(2 * np.pi * f * k / self.fs), np.sin(2 * np.pi * f * k / self.fs)]
        B = np.column_stack(cols)  # DC, tones, flicker: what the residual must not contain
        self._G = B.T @ B
        self._Bpinv = np.linalg.solve(self._G, B.T)  # (m, n): least-squares coefficients
        self._dof = self.n - B.shape[1]

    def amplitudes(self, samples) -> np.ndarray:
        """(W, K, 4) amplitude of each emitter on each anode, per whole window."""
        x = np.asarray(samples, dtype=float)
        if x.ndim != 2 or x.shape[1] != 4:
            raise InputError(f"samples must have shape (N, 4), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise InputError("samples contain non-finite values")
        W = x.shape[0] // self.n
        blocks = x[: W * self.n].reshape(W, self.n, 4)
        z = np.matmul(blocks.transpose(0, 2, 1), self._ref).transpose(0, 2, 1)  # (W, K, 4)
        return np.abs(z) / self.gains[None, None, :]

    def process(self, samples, t0_s: float = 0.0) -> DemodResult:
        x = np.asarray(samples, dtype=float)
        A = self.amplitudes(x)
        W = A.shape[0]
        # noise per anode: the residual after removing the emitters' tones, DC and mains
        blocks = x[: W * self.n].reshape(W, self.n, 4)
        sigma_v = self._residual_sigma(blocks)
        sig_A = sigma_v * self._noise_gain / self.gains[None, :]
        K = len(self.freqs)
        imp = impact_from_anodes(A.reshape(W * K, 4), self.size_m, self.size_m).reshape(W, K, 2)
        J = impact_from_anodes_jacobian(A.reshape(W * K, 4), self.size_m, self.size_m).reshape(
            W, K, 2, 4
        )
        cov = np.einsum("wkia,wa,wkja->wkij", J, sig_A**2, J)
        t = t0_s + (np.arange(W) + 0.5) * self.window_s
        return DemodResult(t, A, sig_A, imp, cov)

    def _residual_sigma(self, blocks: np.ndarray) -> np.ndarray:
        """White-noise sigma per sample and anode: the residual of each window after a
        least-squares fit of DC, the emitters' tones and the 100/200 Hz flicker."""
        W = blocks.shape[0]
        X = blocks.transpose(1, 0, 2).reshape(self.n, W * 4)
        c = self._Bpinv @ X  # fitted coefficients
        resid = np.sum(X * X, axis=0) - np.sum(c * (self._G @ c), axis=0)  # |x|^2 - |Bc|^2
        return np.sqrt(np.maximum(resid, 0.0) / self._dof).reshape(W, 4)


def calibrate_gains(
    samples, test_freq_hz: float, fs_hz: float = 50_000.0, window_s: float = 0.1
) -> np.ndarray:
    """Relative anode gains (4,), mean 1, from an electrical-calibration recording in which
    one test tone of equal amplitude drives all four channels."""
    d = Demodulator(
        [test_freq_hz],
        fs_hz,
        window_s,
        window="rect"
        if abs(test_freq_hz * window_s - round(test_freq_hz * window_s)) < 1e-9
        else "hann",
    )
    A = d.amplitudes(samples).mean(axis=0)[0]  # (4,)
    return A / A.mean()


def simulate_receiver(
    camera,
    world_R_sensor,
    world_t_sensor_m,
    emitters_m,
    freqs_hz,
    duration_s: float,
    rng: np.random.Generator,
    adc: AdcSpec | None = None,
    noise: PsdNoise | None = None,
    gains=None,
    amplitude_at_1m_v: float = 0.5,
):
    """Anode samples of a static receiver at a world pose: each emitter's impact point
    through the lens model (pinhole + distortion, ``lumenpose.sensors.psd.PsdCamera``) and its
    amplitude from the distance (1/d^2), the Lambertian emission angle (emitters face
    down, -z) and the incidence angle on the receiver. Emitters outside the usable PSD
    disc are left out. Returns ``(samples (N, 4), gains (4,), seen (K,) bool,
    impacts_m (K, 2) distorted impact points, NaN where unseen)``."""
    from .frames import transform_to

    E = np.atleast_2d(np.asarray(emitters_m, dtype=float))
    p = transform_to(world_R_sensor, world_t_sensor_m, E)
    seen = camera.in_view(p)
    with np.errstate(invalid="ignore"):
        imp = camera.distort(camera.project(p))
    d = np.linalg.norm(p, axis=1)
    cos_inc = np.clip(p[:, 2] / d, 0, 1)
    world_dir = (np.asarray(world_t_sensor_m) - E) / d[:, None]
    cos_em = np.clip(-world_dir[:, 2], 0, 1)
    amp = np.array(
        [
            received_amplitude_v(di, ce, ci, amplitude_at_1m_v)
            for di, ce, ci in zip(d, cos_em, cos_inc, strict=True)
        ]
    )
    f = np.asarray(freqs_hz, dtype=float)
    v, g = simulate_anodes(
        imp[seen], amp[seen], f[seen], duration_s, rng, adc or AdcSpec(), noise or PsdNoise(), gains
    )
    return v, g, seen, np.where(seen[:, None], imp, np.nan)
