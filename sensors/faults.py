"""Fault injection on record lists (simulation side): what real systems do to data.

Each function returns a new list (inputs are not modified) and, where useful, what it did.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .records import CcdDetection, ImuSample, PsdObservation


def kill_unit(records, unit: int):
    """A dead CCD unit: its reading is NaN in every detection (detections left with no
    reading are dropped)."""
    out = []
    for r in records:
        if isinstance(r, CcdDetection):
            u = r.readings_m.copy()
            u[unit] = np.nan
            if not np.isfinite(u).any():
                continue
            r = replace(r, readings_m=u)
        out.append(r)
    return out


def drop_optical(records, fraction: float, rng: np.random.Generator):
    """Drop ``fraction`` of the optical records at random (occlusion, missed slots)."""
    return [r for r in records if isinstance(r, ImuSample) or rng.uniform() >= fraction]


def outliers(
    records, fraction: float, rng: np.random.Generator, anchor_ids, multipath_m: float = 2e-4
):
    """Corrupt ``fraction`` of the optical records: half get a wrong anchor id (PSD: two
    frequencies confused), half a multipath offset (CCD: ``multipath_m`` on every reading;
    PSD: a quarter of it on each impact coordinate).
    Returns ``(records, corrupted indices)``."""
    out: list = []
    bad: list[int] = []
    ids = np.asarray(anchor_ids)
    for r in records:
        if not isinstance(r, ImuSample) and rng.uniform() < fraction:
            bad.append(len(out))
            wrong = rng.uniform() < 0.5
            if isinstance(r, CcdDetection):
                if wrong:
                    r = replace(r, anchor_id=int(rng.choice(ids[ids != r.anchor_id])))
                else:
                    r = replace(r, readings_m=r.readings_m + multipath_m * rng.choice([-1, 1]))
            elif isinstance(r, PsdObservation):
                if wrong and len(r.emitter_ids) >= 2:  # two frequencies confused
                    e = r.emitter_ids.copy()
                    i, j = rng.choice(len(e), 2, replace=False)
                    e[i], e[j] = e[j], e[i]
                    r = replace(r, emitter_ids=e)
                elif wrong:
                    r = replace(r, emitter_ids=np.array([rng.choice(ids[ids != r.emitter_ids[0]])]))
                else:
                    off = 0.25 * multipath_m * rng.choice([-1, 1], size=r.impacts_m.shape)
                    r = replace(r, impacts_m=r.impacts_m + off)
        out.append(r)
    return out, bad


def outages(records, record_type: type, every_s: float, length_s: float, first_s: float):
    """No records of ``record_type`` in ``[first_s + k every_s, first_s + k every_s +
    length_s)`` for k = 0, 1, ...: a sensor that loses its view for ``length_s`` seconds
    at a time (the agent under a shelf, a hand over the deck)."""

    def out(r) -> bool:
        t = float(r.t_s)
        return isinstance(r, record_type) and t >= first_s and (t - first_s) % every_s < length_s

    return [r for r in records if not out(r)]


def imu_gap(records, t_start_s: float, duration_s: float):
    """No IMU samples in ``[t_start_s, t_start_s + duration_s)``."""
    return [
        r
        for r in records
        if not (isinstance(r, ImuSample) and t_start_s <= r.t_s < t_start_s + duration_s)
    ]


def delay(
    records, fraction: float, max_delay_s: float, rng: np.random.Generator, after_s: float = -np.inf
):
    """Arrival order: ``fraction`` of the optical records after ``after_s`` arrive up to
    ``max_delay_s`` late (their ``t_s`` is unchanged: the measurement time)."""
    arrival = []
    for k, r in enumerate(records):
        late = not isinstance(r, ImuSample) and r.t_s > after_s and rng.uniform() < fraction
        d = rng.uniform(0, max_delay_s) if late else 0.0
        arrival.append((r.t_s + d, k, r))
    return [r for _, _, r in sorted(arrival, key=lambda a: (a[0], a[1]))]
