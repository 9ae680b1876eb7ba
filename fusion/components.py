"""A solved graph's own noise: each sensor's reading-noise scale and the IMU's process-noise
scale, from the graph's residuals (variance component estimation).

The factors of a graph fall into groups ``g``: one per sensor kind (its readings, whitened
by ``lambda_g R``), one for the IMU (``CombinedImuFactor``, whitened by ``q Sigma_pim``),
and the fixed rest (priors: anchors, stations, the first state), which keeps its weight.
Linearised at the solution, the whitened system is ``A dx = b``, ``Lambda = A^T A``; a group's
weighted residual sum ``Omega_g = |r_g|^2`` has the expectation
``(theta_g / theta_g^0) * r_g``, with the group's redundancy
``r_g = n_g - tr(A_g Lambda^-1 A_g^T)`` (its rows minus their share of the unknowns). So

    theta_g <- theta_g * Omega_g / (c_g r_g)                       (Foerstner's iteration)

re-solving the linear system with the new weights each time (W. Foerstner, "Ein Verfahren
zur Schaetzung von Varianz- und Kovarianzkomponenten", *Allgemeine Vermessungs-Nachrichten*
86, 1979; K. R. Koch, *Parameter Estimation and Hypothesis Testing in Linear Models*,
Springer 1999, sec. 3.6). The traces come from Hutchinson's estimator,
``tr(A_g Lambda^-1 A_g^T) = E[z_g^T (A Lambda^-1 A^T z)_g]`` for Rademacher ``z``: one
solve per probe for every group at once (M. F. Hutchinson, *Commun. Statist. Simul.* 19(2),
1990, doi:10.1080/03610919008812866; the Monte-Carlo VCE of J. Kusche, *J. Geodesy* 76,
2003, doi:10.1007/s00190-002-0302-5).

The optical factors carry the graph's Cauchy kernel: a row's weight ``w = 1 / (1 + x^2 /
k^2)`` (``x^2``: its factor's squared whitened error) enters ``A`` and ``b`` as ``sqrt(w)``,
recomputed at each iteration's scale (an outlier's pull on the scale is bounded, ``w x^2 <
k^2``), and ``c_g = E[w m] / E[m]`` for ``m ~ chi2(d)`` makes ``Omega_g`` unbiased for Gaussian
readings. Rows with no weight (a CCD reading's unweighted second coordinate) count neither
in ``n_g`` nor in ``Omega_g``.

Each scale has a floor (``lambda >=`` the stated ``noise_scale``, ``q >= 1``: the
datasheet's noise is a floor). The estimate is the linear system's, at the graph's
linearisation point: the caller rebuilds its graph with the new scales and solves again.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu

from . import chi2

#: the IMU's group label (the optical groups are the sensor kinds)
IMU = "imu"
#: a row whose whitened Jacobian is this small against its group's median carries no weight
_UNWEIGHTED = 1e-4


@dataclass(frozen=True)
class Components:
    """``scales``: group -> its estimated scale (floors applied); ``redundancy``: group ->
    ``r_g`` at the last iteration (how much of the data judged the scale); ``iterations``."""

    scales: dict[str, float]
    redundancy: dict[str, float]
    iterations: int


def cauchy_consistency(d: int, k: float) -> float:
    """``E[w m] / d`` for ``m ~ chi2(d)``, ``w = 1 / (1 + m / k^2)``."""
    from scipy import integrate  # (~0.25 s of import: only where a graph judges its noise)

    f = lambda m: m / (1.0 + m / k**2) * chi2.pdf(m, d)  # noqa: E731
    return integrate.quad(f, 0.0, np.inf)[0] / d


def estimate(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    labels: list,
    scales: dict[str, float],
    floors: dict[str, float],
    probes: int = 12,
    max_iterations: int = 12,
    tol: float = 0.01,
    seed: int = 0,
) -> Components:
    """The groups' scales for ``graph`` (built with ``scales``), solved at ``values``.

    ``labels[i]``: factor ``i``'s group (a sensor kind, :data:`IMU`) or None (fixed weight);
    ``floors``: each group's lowest scale. Iterates Foerstner's update on the linearised
    system until no scale moves by more than ``tol`` (relative) or ``max_iterations``."""
    system = _System(graph, values, labels)
    groups = [g for g in system.groups if g in scales]
    theta0 = np.array([scales[g] for g in groups])
    theta = theta0.copy()
    floor = np.array([floors.get(g, 1.0) for g in groups])
    rng = np.random.default_rng(seed)
    red = np.zeros(len(groups))
    it = 0
    while it < max_iterations:
        it += 1
        omega, red = system.statistics(groups, theta / theta0, probes, rng)
        new = np.maximum(theta * omega / np.maximum(red, 1e-9), floor)
        new = np.where(red > 0.5, new, theta)  # a group the data do not judge stays
        done = np.all(np.abs(new / theta - 1.0) < tol)
        theta = new
        if done:
            break
    return Components(
        dict(zip(groups, theta.tolist(), strict=True)),
        dict(zip(groups, red.tolist(), strict=True)),
        it,
    )


class _System:
    """The graph's whitened rows without their robust weights, grouped, and each robust
    factor's kernel: what :func:`estimate` reweights at each trial scale."""

    def __init__(self, graph, values, labels: list):
        if len(labels) != graph.size():
            raise ValueError(f"{len(labels)} labels for {graph.size()} factors")
        lin = graph.linearize(values)
        S = lin.sparseJacobian_()  # [row, col, value] 1-based; the last column is b
        n_cols = int(S[1].max())
        is_b = S[1] == n_cols
        rows = S[0].astype(np.int64) - 1
        # each factor's rows (the sparse Jacobian stacks them in factor order; a row with
        # no entry, as a zero residual on a constant, leaves no triplet)
        dims = np.array([graph.at(i).dim() for i in range(graph.size())], dtype=np.int64)
        m = int(dims.sum())
        if rows.max() >= m:
            raise ValueError("the linearised graph has more rows than its factors' dims")
        self.b = np.zeros(m)
        self.b[rows[is_b]] = S[2, is_b]
        cols, n_state_cols = _chain_order(lin.keys(), values)
        cols = cols[S[1, ~is_b].astype(np.int64) - 1]
        A = sparse.csr_matrix((S[2, ~is_b], (rows[~is_b], cols)), shape=(m, n_cols - 1))
        # each row's factor; each factor's kernel (k, or 0: Gaussian) and the weight GTSAM
        # linearised it with
        self.factor_of_row = np.repeat(np.arange(graph.size()), dims)
        self.k = np.zeros(graph.size())
        w0 = np.ones(graph.size())
        for i in range(graph.size()):
            nm = getattr(graph.at(i), "noiseModel", lambda: None)()  # None: a marginal
            if isinstance(nm, gtsam.noiseModel.Robust):
                e = graph.at(i).unwhitenedError(values)
                x2 = nm.noise().squaredMahalanobisDistance(e)
                # Cauchy's weight is 1 / (1 + x^2 / k^2): k from one evaluation of it
                wx = nm.robust().weight(1.0)  # type: ignore[attr-defined]  # (stubs)
                self.k[i] = np.sqrt(1.0 / (1.0 / wx - 1.0))
                w0[i] = 1.0 / (1.0 + x2 / self.k[i] ** 2)
        sw = np.sqrt(w0[self.factor_of_row])
        self.A = sparse.diags(1.0 / sw) @ A  # unweighted (whitened at the built scales)
        self.b = self.b / sw
        label_ids = {g: j for j, g in enumerate(dict.fromkeys(x for x in labels if x))}
        self.groups = list(label_ids)
        fg = np.array([label_ids.get(x, -1) if x else -1 for x in labels], dtype=np.int64)
        self.group_of_row = fg[self.factor_of_row]
        self.A = _without_pinned(self.A, self.group_of_row < 0, n_state_cols)
        norms = np.sqrt(np.asarray(self.A.multiply(self.A).sum(axis=1)).ravel())
        weighted = np.ones(m, dtype=bool)
        for j in range(len(self.groups)):
            sel = self.group_of_row == j
            if sel.any():
                weighted[sel] = norms[sel] > _UNWEIGHTED * np.median(norms[sel])
        self.weighted = weighted
        self.dims = dims
        self._consistency: dict[tuple[int, float], float] = {}

    def _c(self, d: int, k: float) -> float:
        key = (d, round(k, 9))
        if key not in self._consistency:
            self._consistency[key] = cauchy_consistency(d, k) if k > 0 else 1.0
        return self._consistency[key]

    def statistics(self, groups: list[str], ratio: np.ndarray, probes: int, rng):
        """``(Omega_g / c_g, r_g)`` of each of ``groups`` with its rows' variance ``ratio``
        times the built one: the linear system re-solved with the reweighted rows."""
        gid = np.array([self.groups.index(g) for g in groups])
        row_scale = np.ones(self.b.size)
        for j, g in enumerate(gid):
            row_scale[self.group_of_row == g] = 1.0 / np.sqrt(ratio[j])
        A = sparse.diags(row_scale) @ self.A
        b = self.b * row_scale
        # robust weights at these scales, from each factor's squared whitened error
        x2 = np.bincount(self.factor_of_row, weights=b * b, minlength=self.k.size)
        robust = self.k > 0
        w = np.ones(self.k.size)
        w[robust] = 1.0 / (1.0 + x2[robust] / self.k[robust] ** 2)
        sw = np.sqrt(w[self.factor_of_row])
        Aw = (sparse.diags(sw) @ A).tocsc()
        bw = b * sw
        # the columns in chain order (the states banded, the rest last): no reordering
        # (and symmetric positive definite: diagonal pivots, no pivoting's fill-in)
        lu = splu(
            (Aw.T @ Aw).tocsc(), permc_spec="NATURAL", diag_pivot_thresh=0.0,
            options={"SymmetricMode": True},
        )  # fmt: skip
        dx = lu.solve(Aw.T @ bw)
        r = bw - Aw @ dx  # the weighted residual after the re-solve
        # Hutchinson: z^T (H z) restricted to each group's rows, H = Aw Lambda^-1 Aw^T
        tr = np.zeros(len(gid))
        for _ in range(probes):
            z = rng.choice((-1.0, 1.0), size=b.size) * self.weighted
            hz = Aw @ lu.solve(Aw.T @ z)
            zhz = z * hz
            for j, g in enumerate(gid):
                tr[j] += zhz[self.group_of_row == g].sum()
        tr /= probes
        omega, red = np.zeros(len(gid)), np.zeros(len(gid))
        for j, g in enumerate(gid):
            rows = (self.group_of_row == g) & self.weighted
            fac = np.unique(self.factor_of_row[rows])
            n_g = rows.sum()
            # the consistency of the group's kernel: its factors share one dim and k
            d = max(1, int(round(n_g / max(fac.size, 1))))
            k = float(np.median(self.k[fac])) if fac.size else 0.0
            omega[j] = np.sum(r[rows] ** 2) / self._c(d, k)
            red[j] = n_g - tr[j]
        return omega, red


_STATE = {ord("x"): 0, ord("v"): 6, ord("b"): 9}  # a state's blocks: [X (6), V (3), B (6)]


def _key_dim(values: gtsam.Values, key: int) -> int:
    typed = ((values.atPose3, 6), (values.atPoint3, 3), (values.atConstantBias, 6))
    for at, dim in (*typed, (values.atRot3, 3)):
        try:
            at(key)
            return dim
        except RuntimeError:
            pass
    return int(np.size(values.atVector(key)))


def _chain_order(keys, values: gtsam.Values) -> tuple[np.ndarray, int]:
    """The new column of each of GTSAM's columns (its sorted keys, each key's dims in turn):
    state ``k``'s ``[X, V, B]`` at ``15 k``, every other variable after the last state;
    and the number of state columns.
    The information matrix is then banded but for its last rows and columns, and its
    factorisation in this order fills in only there."""
    keys = list(keys)
    dims = [_key_dim(values, k) for k in keys]
    # the states by index (a fixed-lag window's start at its oldest)
    rank = {k: j for j, k in enumerate(sorted({
        gtsam.Symbol(key).index() for key in keys if gtsam.Symbol(key).chr() in _STATE
    }))}  # fmt: skip
    n_states = len(rank)
    new, base = [], 15 * n_states
    for key, d in zip(keys, dims, strict=True):
        sym = gtsam.Symbol(key)
        if sym.chr() in _STATE:
            new.append(15 * rank[sym.index()] + _STATE[sym.chr()] + np.arange(d))
        else:
            new.append(base + np.arange(d))
            base += d
    order = np.concatenate(new)
    if np.unique(order).size != order.size or order.max() + 1 != order.size:
        raise ValueError("the graph's states are not X, V, B at every index")
    return order, 15 * n_states


def _without_pinned(A: sparse.csr_matrix, prior_rows: np.ndarray, n_state_cols: int):
    """``A`` without the columns of the variables beyond the states (anchors, stations)
    that their priors determine more than the data do (a surveyed anchor pinned at
    ``anchor_sigma_floor_m``): taken as constants, each shifts the redundancy by under
    half its dims in all, and the factorisation has no border to fill in (225 anchors
    times 300 000 state columns would be 0.5 GB)."""
    A2 = A.multiply(A).tocsc()
    prior = np.asarray(A2[prior_rows].sum(axis=0)).ravel()
    data = np.asarray(A2[~prior_rows].sum(axis=0)).ravel()
    keep = np.ones(A.shape[1], dtype=bool)
    keep[n_state_cols:] = prior[n_state_cols:] < data[n_state_cols:]
    return A[:, np.flatnonzero(keep)]
