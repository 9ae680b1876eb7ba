"""Linear-CCD line images: exposure simulation and spot detection (raw signal -> reading).

A TCD1304-class line sensor by default: 3648 pixels of 8 um (29.18 mm, centred on the
paper's 60-90 mm sensing range), 16-bit ADC. One exposure of an LED through the
cylindrical lens (per pixel ``i``, in electrons)::

    mu_i = b + N_spot * integral over pixel i of LSF(x - x0)          (LSF: Gaussian, sigma_lsf)

``N_spot`` falls with the inverse square of the distance and with the cosines of the
emission (Lambertian) and incidence angles; ``b`` is the ambient background plus dark
signal. The recorded counts add photon shot noise (Poisson), read noise (Gaussian), the
conversion gain, ADC quantisation and saturation.

Spot detection (:func:`detect_spots`, vectorised over many lines): background and noise
from the median and MAD of the line, a threshold of ``k`` noise sigmas, the brightest
region; then the sub-pixel centre by an intensity-weighted centroid, a parabolic fit or a
Gaussian (log-parabola) fit of the three pixels around the peak; and a quality record
(peak, SNR, width, a reading sigma from the photon statistics). No spot, two spots and a
saturated spot are reported as such, with ``reading_m`` NaN - never a made-up reading.

Cramer-Rao bound of the spot position (Poisson + read noise):
``1/sigma^2 = sum_i (d mu_i / d x0)^2 / (mu_i + sigma_read^2)`` (:func:`spot_crb_m`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import erf

from .errors import InputError

NO_SPOT, OK, TWO_SPOTS, SATURATED = 0, 1, 2, 3
STATUS_NAMES = {NO_SPOT: "no_spot", OK: "ok", TWO_SPOTS: "two_spots", SATURATED: "saturated"}


@dataclass(frozen=True)
class LineSensorSpec:
    n_pixels: int = 3648
    pitch_m: float = 8e-6
    start_m: float = 0.075 - 3648 * 8e-6 / 2  # coordinate of pixel 0's left edge (reading axis)
    bit_depth: int = 16
    full_well_e: float = 100_000.0
    read_noise_e: float = 30.0
    dark_e: float = 50.0  # dark signal per exposure
    offset_adu: float = 200.0  # ADC black level

    @property
    def gain_e_per_adu(self) -> float:
        return self.full_well_e / (2**self.bit_depth - 1 - self.offset_adu)

    @property
    def adc_max(self) -> int:
        return 2**self.bit_depth - 1

    def pixel_centres_m(self) -> np.ndarray:
        return self.start_m + (np.arange(self.n_pixels) + 0.5) * self.pitch_m

    def reading_to_pixel(self, reading_m) -> np.ndarray:
        """Continuous pixel coordinate (pixel i spans [i, i+1)) of a reading."""
        return (np.asarray(reading_m) - self.start_m) / self.pitch_m


@dataclass(frozen=True)
class Exposure:
    """A typical indoor exposure (defaults): an IR LED at 2 m gives 7 000 photo-electrons
    in its spot over 1 000 e- of ambient light per pixel - about 0.5 um reading sigma with
    the centroid (benchmarks/ccd_centroid.py measures it)."""

    spot_e: float = 7_000.0  # photo-electrons in the whole spot at the reference distance
    lsf_sigma_px: float = 2.0  # line-spread function 1-sigma, pixels
    background_e: float = 1_000.0  # ambient light per pixel
    reference_distance_m: float = 2.0


def spot_electrons(
    exp: Exposure, distance_m: float, cos_emission: float = 1.0, cos_incidence: float = 1.0
) -> float:
    """``N_spot`` at ``distance_m``: inverse square, Lambertian emitter, lens incidence."""
    return exp.spot_e * (exp.reference_distance_m / distance_m) ** 2 * cos_emission * cos_incidence


def expected_electrons(spec: LineSensorSpec, x0_px, n_spot_e, lsf_sigma_px, background_e):
    """Mean electrons per pixel (..., n_pixels) of spots centred at ``x0_px`` (pixel units)."""
    edges = np.arange(spec.n_pixels + 1, dtype=float)
    x0 = np.atleast_1d(np.asarray(x0_px, dtype=float))[:, None]
    n = np.atleast_1d(np.asarray(n_spot_e, dtype=float))[:, None]
    s = np.sqrt(2.0) * lsf_sigma_px
    cdf = 0.5 * (1 + erf((edges[None, :] - x0) / s))
    return background_e + spec.dark_e + n * np.diff(cdf, axis=1)


def simulate_lines(
    spec: LineSensorSpec,
    readings_m,
    n_spot_e,
    rng: np.random.Generator,
    lsf_sigma_px: float = 2.0,
    background_e: float = 500.0,
) -> np.ndarray:
    """Counts (N, n_pixels) uint16 of exposures with spots at ``readings_m`` (N,) (NaN: none)."""
    r = np.atleast_1d(np.asarray(readings_m, dtype=float))
    n = np.broadcast_to(np.asarray(n_spot_e, dtype=float), r.shape)
    x0 = np.where(np.isfinite(r), spec.reading_to_pixel(np.nan_to_num(r)), 0.0)
    mu = expected_electrons(spec, x0, np.where(np.isfinite(r), n, 0.0), lsf_sigma_px, background_e)
    e = rng.poisson(mu).astype(float) + rng.normal(0.0, spec.read_noise_e, mu.shape)
    adu = np.round(e / spec.gain_e_per_adu + spec.offset_adu)
    return np.clip(adu, 0, spec.adc_max).astype(np.uint16)


def spot_crb_m(
    spec: LineSensorSpec,
    reading_m: float,
    n_spot_e: float,
    lsf_sigma_px: float = 2.0,
    background_e: float = 500.0,
) -> float:
    """Cramer-Rao bound (m, 1-sigma) of the spot position (quantisation ignored)."""
    x0 = spec.reading_to_pixel(reading_m)
    h = 1e-4
    mu = expected_electrons(spec, x0, n_spot_e, lsf_sigma_px, background_e)[0]
    dmu = (
        expected_electrons(spec, x0 + h, n_spot_e, lsf_sigma_px, background_e)[0]
        - expected_electrons(spec, x0 - h, n_spot_e, lsf_sigma_px, background_e)[0]
    ) / (2 * h)
    info = np.sum(dmu**2 / (mu + spec.read_noise_e**2))
    return float(spec.pitch_m / np.sqrt(info))


@dataclass(frozen=True)
class SpotResults:
    """Per line: ``reading_m`` (NaN unless status OK), ``status`` (NO_SPOT, OK, TWO_SPOTS,
    SATURATED), ``peak_adu`` above background, ``snr`` (peak / noise), ``width_px`` (RMS
    width), ``sigma_m`` (1-sigma of the reading from the photon statistics)."""

    reading_m: np.ndarray
    status: np.ndarray
    peak_adu: np.ndarray
    snr: np.ndarray
    width_px: np.ndarray
    sigma_m: np.ndarray

    def names(self) -> list[str]:
        return [STATUS_NAMES[int(s)] for s in self.status]


def detect_spots(
    lines,
    spec: LineSensorSpec,
    method: str = "centroid",
    k_sigma: float = 8.0,
    half_window_px: int = 8,
    background_stride: int = 8,
    max_half_window_px: int = 24,
) -> SpotResults:
    """Find the LED spot in each line (N, n_pixels) and its sub-pixel centre.

    ``method``: ``"centroid"`` (intensity-weighted, background-subtracted, over +-3 RMS
    widths: a first pass over +-``half_window_px`` measures the width), ``"parabola"`` or
    ``"gaussian"`` (three-point fits around the peak). Background and noise: median and
    MAD of every ``background_stride``-th pixel (the spot covers a few dozen pixels of 3648).
    A second region above threshold farther than ``3 * half_window_px`` from the first, with
    a peak above half the first's, is TWO_SPOTS; any pixel at the ADC maximum near the peak
    is SATURATED.
    """
    if method not in ("centroid", "parabola", "gaussian"):
        raise InputError(f"method must be centroid, parabola or gaussian, got {method!r}")
    L = np.asarray(lines)
    if L.ndim == 1:
        L = L[None, :]
    if L.ndim != 2 or L.shape[1] != spec.n_pixels:
        raise InputError(f"lines must have shape (N, {spec.n_pixels}), got {L.shape}")
    N, P = L.shape
    sub = L[:, ::background_stride].astype(np.float32)
    bg = np.median(sub, axis=1)
    noise = 1.4826 * np.median(np.abs(sub - bg[:, None]), axis=1)
    noise = np.maximum(noise, 0.5)
    ipk = np.argmax(L, axis=1)  # the background is constant per line: argmax of the raw line
    rows = np.arange(N)
    peak = L[rows, ipk].astype(np.float32) - bg
    status = np.full(N, OK, dtype=np.int8)
    status[peak < k_sigma * noise] = NO_SPOT
    # two spots: blank the main spot (+-3 windows) in a copy, look again
    w = half_window_px
    L2 = L.copy()
    blank = np.clip(ipk[:, None] + np.arange(-3 * w, 3 * w + 1)[None, :], 0, P - 1)
    L2[rows[:, None], blank] = 0
    second = L2.max(axis=1).astype(np.float32) - bg
    status[(status == OK) & (second > np.maximum(0.5 * peak, k_sigma * noise))] = TWO_SPOTS
    # window around the peak: +-3 RMS widths (two passes), masked inside a fixed maximum
    W = max_half_window_px
    lo = np.clip(ipk - W, 0, P - 2 * W - 1)
    win_idx = lo[:, None] + np.arange(2 * W + 1)[None, :]
    raw_win = L[rows[:, None], win_idx].astype(np.float32)
    win = raw_win - bg[:, None]
    centres = win_idx + 0.5
    near = np.abs(win_idx - ipk[:, None]) <= w
    status[(status == OK) & np.any((raw_win >= spec.adc_max) & near, axis=1)] = SATURATED
    xc = ipk + 0.5
    width = np.full(N, float(w) / 3.0)
    for it in range(3):
        # first pass +-half_window_px around the peak, then +-3 RMS widths around the centre
        half = np.full(N, float(w)) if it == 0 else np.clip(3.0 * width, 3.0, float(W))
        d = np.abs(centres - xc[:, None])
        mask = np.clip(half[:, None] + 0.5 - d, 0.0, 1.0)  # fractional edge pixels
        pos = mask * win
        tot = pos.sum(axis=1)
        tot_safe = np.where(tot > 0, tot, 1.0)
        xc = (pos * centres).sum(axis=1) / tot_safe
        width = np.sqrt(
            np.maximum(
                (np.clip(pos, 0, None) * (centres - xc[:, None]) ** 2).sum(axis=1)
                / np.maximum(np.clip(pos, 0, None).sum(axis=1), 1e-12),
                1e-6,
            )
        )
    if method == "centroid":
        x = xc
    else:
        i0 = np.clip(ipk, 1, P - 2)
        ym, y0, yp = (L[rows, i0 + d].astype(np.float32) - bg for d in (-1, 0, 1))
        if method == "gaussian":
            ym, y0, yp = (np.log(np.maximum(v, 1e-3)) for v in (ym, y0, yp))
        den = ym - 2 * y0 + yp
        den = np.where(np.abs(den) > 1e-12, den, -1e-12)
        x = i0 + 0.5 + 0.5 * (ym - yp) / den
    # reading sigma from photon statistics of the centroid: var = sum (x_i - x)^2 var_i / tot^2
    g = spec.gain_e_per_adu
    var_i = (np.clip(raw_win - spec.offset_adu, 0, None) * g + spec.read_noise_e**2) / g**2
    sig_px = np.sqrt((mask * var_i * (centres - x[:, None]) ** 2).sum(axis=1)) / tot_safe
    reading = spec.start_m + x * spec.pitch_m
    ok = status == OK
    return SpotResults(
        np.where(ok, reading, np.nan),
        status,
        peak,
        peak / noise,
        width,
        np.where(ok, sig_px * spec.pitch_m, np.nan),
    )
