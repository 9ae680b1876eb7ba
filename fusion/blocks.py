"""The EKF's optional state blocks, each a component that a configuration has or not.

A block owns one field of the filter's state (:class:`~lumenpose.fusion.ekf.FilterState`:
``td_s``, ``mountings``, ``stations``, ``anchors``), its columns in the error state
(:class:`~lumenpose.fusion.state.StateLayout`) and everything the filter does with it:

- ``start(kept)``: its estimate and covariance block at a (re)start (``kept``: what
  :meth:`keep` took from the state before a restart; None: the first start);
- ``keep(x)``: what a restart carries over;
- ``walk(P, T)``: its process noise over ``T`` seconds (added in place);
- ``retract(value, dx)``: ``value [+] dx`` (its columns of ``dx``);
- ``rows(model, record, value)``: the arguments its value gives a model's ``ekf_rows``
  (None: the block does not take part in this record), and ``extra_rows(...)``: the rows
  in its columns, ``(H_extra, cols)``, from the model's rows as it gave them (by the pose
  it was given);
- ``shift(model, value)`` (the mountings only): the pose the model is given instead of the
  body's, and how its rows map back (:class:`Mountings`).

The filter iterates the blocks it has (:func:`blocks_for`); none of them names another.
The equations are in :mod:`lumenpose.fusion.ekf`'s docstring.
"""

from __future__ import annotations

import math
from dataclasses import replace

import gtsam
import numpy as np

from lumenpose.sensors.agent import Mounting

from .models import EkfRows
from .state import StateLayout


class TimeOffset:
    """The estimated sensor's time offset ``td`` (1 state, s; ``config.offset_estimated``): a
    random walk (``time_offset_walk_s_sqrt_s``) from ``N(its time_offset_s,
    time_offset_sigma_s^2)``; a
    restart keeps the estimate, with the prior's sigma. (It moves every reading's pose: the
    filter's reading-pose extrapolation, not rows of its own.)"""

    field = "td_s"

    def __init__(self, config, layout: StateLayout):
        self.cols = layout.cols("time_offset")
        self.col = int(self.cols[0])
        self.value0 = config.offset_estimated.time_offset_s  # the stated one
        self.var0 = config.time_offset_sigma_s**2
        self.walk_var = config.time_offset_walk_s_sqrt_s**2

    def start(self, kept):
        return (self.value0 if kept is None else kept), np.array([[self.var0]])

    def keep(self, x):
        return x.td_s

    def walk(self, P: np.ndarray, T: float) -> None:
        P[self.col, self.col] += self.walk_var * T

    def retract(self, value: float, dx: np.ndarray) -> float:
        return value + dx[self.col]

    def rows(self, model, record, value):
        return None

    def sigma(self, P: np.ndarray) -> float:
        return math.sqrt(P[self.col, self.col])


class _Constant:
    """A set of constant blocks (no process noise), one per id, from a prior about their
    configured values; a restart keeps the estimates and their covariance block. A
    subclass sets ``cols_of`` (id -> columns), ``value0`` and ``cov0``."""

    field: str
    cols_of: dict
    value0: dict
    cov0: np.ndarray

    @property
    def cols(self) -> np.ndarray:
        return np.concatenate(list(self.cols_of.values()))

    def start(self, kept):
        return (dict(self.value0), self.cov0.copy()) if kept is None else kept

    def keep(self, x):
        c = self.cols
        return dict(getattr(x, self.field)), x.P[np.ix_(c, c)].copy()

    def walk(self, P: np.ndarray, T: float) -> None:
        pass  # constant


class Stations(_Constant):
    """The Lighthouse stations' poses (6 states each, ``[dtheta, do]``: the station at
    ``(R_st Exp(dtheta), o + R_st do)``), constant, from a prior of ``station_sigma_rad`` /
    ``station_sigma_m`` about the configured poses; a restart keeps the estimates and their
    covariance block. A sweep of a refined station gains ``H_S`` in its columns."""

    field = "stations"

    def __init__(self, config, layout: StateLayout):
        ids = layout.blocks("station")
        self.cols_of = {bs: layout.cols(("station", bs)) for bs in ids}
        self.value0 = {bs: config.lighthouse.stations[bs] for bs in ids}
        prior = np.array([config.station_sigma_rad] * 3 + [config.station_sigma_m] * 3) ** 2
        self.cov0 = np.diag(np.tile(prior, len(ids)))

    def retract(self, value: dict, dx: np.ndarray) -> dict:
        out = dict(value)
        for bs, c in self.cols_of.items():
            st, d = out[bs], dx[c]
            R_st = st.R @ gtsam.Rot3.Expmap(d[:3]).matrix()
            out[bs] = replace(st, origin_m=st.origin_m + st.R @ d[3:], R=R_st)
        return out

    def rows(self, model, record, value):
        if model.kind != "lighthouse" or record.base_station not in self.cols_of:
            return None
        return {"station": value[record.base_station]}

    def extra_rows(self, model, record, R1, p1, value, rows: EkfRows):
        H = model.station_rows(record, R1, p1, value[record.base_station])
        return H, self.cols_of[record.base_station]


class Anchors(_Constant):
    """The anchors' world positions (3 states each, m), constant, from a prior of
    ``anchor_sigma_m`` about the surveyed ones; a restart keeps them as the stations. A
    CCD or PSD reading gains its model's ``H_anchor`` in its anchor's columns (and its ``R``
    no longer carries the survey error)."""

    field = "anchors"

    def __init__(self, config, layout: StateLayout, positions: dict):
        ids = layout.blocks("anchor")
        self.cols_of = {a: layout.cols(("anchor", a)) for a in ids}
        self.value0 = {a: positions[a] for a in ids}
        self.cov0 = np.diag(np.full(3 * len(ids), config.anchor_sigma_m**2))

    def retract(self, value: dict, dx: np.ndarray) -> dict:
        return {a: p + dx[self.cols_of[a]] for a, p in value.items()}

    def rows(self, model, record, value):
        return {"anchors": value} if model.anchor_block else None

    def extra_rows(self, model, record, R1, p1, value, rows: EkfRows):
        """``(H_A, cols)``: each block's ``H_anchor`` in its own anchor's three columns."""
        assert rows.H_anchor is not None, "a model with anchor_block gives H_anchor"
        ids = list(dict.fromkeys(key[1] for key in rows.keys))
        where = {a: 3 * j for j, a in enumerate(ids)}
        H_A = np.zeros((len(rows.z), 3 * len(ids)))
        for b, key in enumerate(rows.keys):
            r, j = slice(b * rows.dof, (b + 1) * rows.dof), where[key[1]]
            H_A[r, j : j + 3] = rows.H_anchor[r]
        return H_A, np.concatenate([self.cols_of[a] for a in ids])


class Mountings(_Constant):
    """The estimated sensors' mountings ``body_T_sensor`` (6 states each, by kind:
    ``M = M_hat Exp(dm)``, ``dm = [dtheta, dt]`` in the sensor frame, GTSAM's ``Pose3``
    tangent), constant, from a prior of ``mounting_sigma_rad`` / ``mounting_sigma_m`` about
    the stated mounting ``M0``; a restart keeps them as the stations.

    A model predicts its readings through its stated ``M0``. At the estimate ``M_hat`` the
    filter gives it the body pose ``B' = B D``, ``D = M_hat M0^-1``, so that ``B' M0 = B
    M_hat``; with ``H'`` the model's rows by ``B'``'s right perturbation,

        B Exp(db) D = B D Exp(Ad(D^-1) db)          ->  H_body     = H' Ad(D^-1)
        B M_hat Exp(dm) M0^-1 = B D Exp(Ad(M0) dm)  ->  H_mounting = H' Ad(M0)

    (``Ad(T)`` the ``Pose3`` adjoint, ``T Exp(xi) T^-1 = Exp(Ad(T) xi)``). The rotation of
    a sensor the readings do not orient (a UWB tag) gets zero rows: it stays at its prior.
    An iterated update relinearises the mounting with the body pose (a prior of a degree
    is, at a metre, 150 um of second order: more than a CCD reading's noise)."""

    field = "mountings"

    def __init__(self, config, layout: StateLayout):
        kinds = layout.blocks("mounting")
        self.cols_of = {k: layout.cols(("mounting", k)) for k in kinds}
        self.value0 = {k: config.require(k).mounting for k in kinds}
        cov = []
        for k in kinds:
            s = config.require(k)
            cov += [s.mounting_sigma_rad**2] * 3 + [s.mounting_sigma_m**2] * 3
        self.cov0 = np.diag(cov)
        self._pose0 = {k: _pose(m) for k, m in self.value0.items()}
        self._ad0 = {k: p.AdjointMap() for k, p in self._pose0.items()}

    def widen(self, P: np.ndarray, value: dict, pose_cols: np.ndarray) -> None:
        """At a (re)start: the start-up graph placed the body through the mountings as it
        took them (``value``), so the body pose is that uncertain too; ``P``'s pose block
        gains ``Ad(M) Sigma_M Ad(M)^T`` for each (``B M`` is what the readings fixed:
        ``B Exp(-Ad(M) dm) M Exp(dm) = B M``). Uncorrelated: the readings that follow tie
        the body to each mounting by the share they each have in fixing it."""
        P_pp = np.zeros((6, 6))
        for k, c in self.cols_of.items():
            A = _pose(value[k]).AdjointMap()
            P_pp += A @ P[np.ix_(c, c)] @ A.T
        P[np.ix_(pose_cols, pose_cols)] += P_pp

    def retract(self, value: dict, dx: np.ndarray) -> dict:
        out = dict(value)
        for k, c in self.cols_of.items():
            M = _pose(out[k]).compose(gtsam.Pose3.Expmap(dx[c]))
            out[k] = Mounting(M.rotation().matrix(), np.asarray(M.translation(), dtype=float))
        return out

    def rows(self, model, record, value):
        return None  # the model takes the shifted pose (shift), not an argument

    def shift(self, model, value):
        """``(R_D, t_D, Ad(D^-1))`` of ``D = M_hat M0^-1`` for ``model``'s kind, or None if
        its mounting is not estimated."""
        if model.kind not in self.cols_of:
            return None
        D = _pose(value[model.kind]).compose(self._pose0[model.kind].inverse())
        return D.rotation().matrix(), np.asarray(D.translation()), D.inverse().AdjointMap()

    def extra_rows(self, model, record, R1, p1, value, rows: EkfRows):
        """``(H' Ad(M0), cols)``: ``rows.H`` still the model's own (by the shifted pose)."""
        return self.mounting_rows(model, rows.H), self.cols_of[model.kind]

    def mounting_rows(self, model, H: np.ndarray) -> np.ndarray:
        """``H' Ad(M0)``: the rows by the mounting from the model's by the shifted pose."""
        return H @ self._ad0[model.kind]


def _pose(m: Mounting) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(m.R), m.t_m)


def blocks_for(config, layout: StateLayout, positions: dict) -> list:
    """The optional blocks of ``layout``, in its order."""
    out: list = []
    if "time_offset" in layout:
        out.append(TimeOffset(config, layout))
    if layout.blocks("mounting"):
        out.append(Mountings(config, layout))
    if layout.blocks("station"):
        out.append(Stations(config, layout))
    if layout.blocks("anchor"):
        out.append(Anchors(config, layout, positions))
    return out
