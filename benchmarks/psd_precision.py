"""PSD precision in simulation: seed 001's Figure 12 and Figure 14 experiments.

    python benchmarks/psd_precision.py [--quick]

Figure 12: the 2-sigma semi-major axis of the impact-point scatter, ``a = sqrt(5.991 l1)``,
projected to the motion plane (x H/f, H = 2478 mm, f = 7.08 mm), averaged over impact
positions, against the integration time 1 ms ... 1 s. Figure 14: the same axis at 200
measurements/s (5 ms windows) with the emitter centred, for 12 distances 565 ... 2765 mm,
normalised to the closest (R/R0), beside (d/d0)^2. The anode noise density is tuned once so
the 10 ms point is the paper's 5.9 mm (``PsdNoise.white_v_rthz``); everything else follows.
Also: demodulation throughput (4 anodes x 50 kS/s x 4 emitters) as a real-time factor.
Results: benchmarks/results/psd_precision.json.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

try:
    from benchmarks._common import fmt_table, write_results
except ModuleNotFoundError:  # run as a script
    from _common import fmt_table, write_results

from lumenpose.sensors.psd_signal import (
    Demodulator,
    PsdNoise,
    received_amplitude_v,
    simulate_anodes,
)
from lumenpose.sensors.scenario import PSD_REFERENCE_DISTANCE_M

FREQS = (6000.0, 8000.0, 10000.0, 14000.0)
H_MM, F_MM = 2478.0, 7.08
IMPACTS = np.array([[0.0, 0.0], [1.5e-3, -1.0e-3], [-2.0e-3, 1.5e-3], [2.5e-3, 2.0e-3]])


def semi_major_mm(impacts: np.ndarray, truth: np.ndarray) -> float:
    C = np.cov((impacts - truth).T)
    return float(np.sqrt(5.991 * np.linalg.eigvalsh(C).max()) * 1e3 * H_MM / F_MM)


def vs_integration(times_ms, duration_s: float, rng, noise: PsdNoise) -> list[dict]:
    amp = np.full(4, received_amplitude_v(PSD_REFERENCE_DISTANCE_M))
    v, _ = simulate_anodes(IMPACTS, amp, FREQS, duration_s, rng, noise=noise)
    rows = []
    for T in times_ms:
        d = Demodulator(FREQS, window_s=T * 1e-3)
        r = d.process(v)
        if r.impacts_m.shape[0] < 8:
            continue
        a = [semi_major_mm(r.impacts_m[:, k], IMPACTS[k]) for k in range(4)]
        rows.append(
            {
                "window_ms": T,
                "windows": int(r.impacts_m.shape[0]),
                "window": d.window,
                "a_mean_mm": float(np.mean(a)),
                "a_per_emitter_mm": a,
            }
        )
    return rows


def vs_distance(dists_mm, rng, noise: PsdNoise, duration_s: float = 2.0) -> list[dict]:
    rows = []
    for dmm in dists_mm:
        amp = np.array([received_amplitude_v(dmm * 1e-3)])
        v, _ = simulate_anodes(IMPACTS[:1], amp, FREQS[:1], duration_s, rng, noise=noise)
        r = Demodulator(FREQS[:1], window_s=0.005).process(v)
        rows.append({"distance_mm": dmm, "a_mm": semi_major_mm(r.impacts_m[:, 0], IMPACTS[0])})
    a0, d0 = rows[0]["a_mm"], rows[0]["distance_mm"]
    for r in rows:
        r["ratio"] = r["a_mm"] / a0
        r["d2_ratio"] = (r["distance_mm"] / d0) ** 2
    return rows


def throughput(rng, seconds: float = 5.0) -> float:
    amp = np.full(4, received_amplitude_v(2.478))
    v, _ = simulate_anodes(IMPACTS, amp, FREQS, seconds, rng)
    d = Demodulator(FREQS, window_s=0.01)
    d.process(v[:5000])
    t0 = time.perf_counter()
    d.process(v)
    return seconds / (time.perf_counter() - t0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    dur = 10.0 if args.quick else 60.0
    times = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)
    out = {"paper": {"a_10ms_mm": 5.9, "a_1s_mm": "< 1"}}
    out["integration"] = vs_integration(times, dur, rng, PsdNoise())
    out["integration_with_1f"] = vs_integration(
        times, dur, rng, PsdNoise(flicker_v_rthz_at_1hz=2e-5)
    )
    print("Figure 12: 2-sigma semi-major axis in the motion plane vs integration time")
    f1 = {r["window_ms"]: r["a_mean_mm"] for r in out["integration_with_1f"]}
    print(
        fmt_table(
            ["window ms", "windows", "window fn", "a mm (white)", "a mm (+1/f)", "paper"],
            [
                [
                    r["window_ms"],
                    r["windows"],
                    r["window"],
                    r["a_mean_mm"],
                    f1.get(r["window_ms"], np.nan),
                    "5.9" if r["window_ms"] == 10 else ("< 1" if r["window_ms"] == 1000 else ""),
                ]
                for r in out["integration"]
            ],
        )
    )
    dists = np.linspace(565, 2765, 12)
    out["distance"] = vs_distance(dists, rng, PsdNoise(), 1.0 if args.quick else 4.0)
    print("\nFigure 14: semi-major axis vs distance (200 meas/s), normalised to 565 mm")
    print(
        fmt_table(
            ["distance mm", "a mm", "R/R0", "(d/d0)^2"],
            [[r["distance_mm"], r["a_mm"], r["ratio"], r["d2_ratio"]] for r in out["distance"]],
        )
    )
    out["demod_realtime_factor"] = throughput(rng)
    print(
        f"\ndemodulation (4 anodes x 50 kS/s x 4 emitters, 10 ms windows): "
        f"{out['demod_realtime_factor']:.0f}x real time on one core (goal >= 100x)"
    )
    print(f"wrote {write_results('psd_precision', out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
