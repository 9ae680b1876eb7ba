"""Marginal covariances of every state of a batch graph in one pass (O(states)).

The batch graph is a chain with a border: states ``[X(k), V(k), B(k)]`` (15 dims) are joined
only to their neighbours (``CombinedImuFactor``), and the anchors ``L(i)`` (3 dims each)
to the states that saw them. Ordered state by state with the anchors last, the
information matrix is an arrow: ``H = [[T, C], [C^T, A]]`` with ``T`` block tridiagonal.
GTSAM's ``Marginals`` answers one query at a time on its Bayes tree; here the whole diagonal
comes out of one forward and one backward sweep (the two timed side by side in
``benchmarks/fusion_speed.py``).

- Block Cholesky of ``T = L L^T`` (``L`` block lower bidiagonal), forward: ``L_k L_k^T =
  M_k``, ``G_k = L_k^-1 T_k,k+1``, ``M_k+1 = T_k+1,k+1 - G_k^T G_k``.
- Anchors: ``Z = L^-1 C`` (forward, ``Z_k = L_k^-1 (C_k - G_k-1^T Z_k-1)``), then the
  Schur complement ``S = A - Z^T Z`` and ``Sigma_LL = S^-1``.
- Backward: ``x^T T x = |L^T x|^2`` is a Gaussian Bayes net ``L_k^T x_k + G_k x_k+1 = e_k``,
  so ``[T^-1]_kk = L_k^-T L_k^-1 + K_k [T^-1]_k+1,k+1 K_k^T`` with ``K_k = L_k^-T G_k``;
  ``W = T^-1 C = L^-T Z`` (``W_k = L_k^-T (Z_k - G_k W_k+1)``); and the marginal is
  ``Sigma_kk = [T^-1]_kk + W_k Sigma_LL W_k^T`` (the Schur complement's inverse).

The information matrix is GTSAM's own: the graph linearised at the estimate
(``sparseJacobian_``, robust weights and noise models baked in), exactly what
``Marginals`` factors. Tested against it.
"""

from __future__ import annotations

import gtsam
import numpy as np
from numba import njit
from scipy import sparse

_STATE = {ord("x"): (0, 6), ord("v"): (6, 3), ord("b"): (9, 6)}  # offset, dim in a state
_NS = 15  # state dims, in the order [X (6), V (3), B (6)]


class NotAChainError(ValueError):
    """A factor joins states that are not neighbours: ask GTSAM's Marginals instead."""


def chain_marginals(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n_states: int, seg: int = 0
):
    """``(n_states, 15, 15)`` marginal covariances of ``[X(k), V(k), B(k)]`` (the order of
    ``Marginals.jointMarginalCovariance([X(k), V(k), B(k)])``) of ``graph`` at ``values``.
    Raises :class:`NotAChainError` if the graph is not a chain of states plus anchors.
    ``seg``: states per segment of the anchor term's checkpoints (0: ``sqrt(n_states)``;
    the result does not depend on it)."""
    lin = graph.linearize(values)
    col_to, n_anchor_dims = _columns(lin.keys(), n_states, values)
    S = lin.sparseJacobian_()  # [row, col, value], 1-based; the last column is b
    keep = S[1] <= col_to.size
    rows = S[0, keep].astype(np.int64) - 1
    cols = col_to[S[1, keep].astype(np.int64) - 1]
    dim = n_states * _NS + n_anchor_dims
    A = sparse.csr_matrix((S[2, keep], (rows, cols)), shape=(int(rows.max()) + 1, dim))
    H = (A.T @ A).tocoo()
    D, Bk, C, Aa = _blocks(H.row, H.col, H.data, n_states, n_anchor_dims)
    seg = seg if seg > 0 else max(1, int(np.sqrt(n_states)))
    return _sweeps(D, Bk, C.indptr, C.indices, C.data, Aa, seg)


def _columns(keys, n_states: int, values) -> tuple[np.ndarray, int]:
    """The new column (state-major, anchors last) of each of GTSAM's (sorted keys); an
    anchor is any ``Point3`` variable (an LED anchor ``l``, a UWB anchor ``u``, ...)."""
    new: list[np.ndarray] = []
    anchors = 0
    base = n_states * _NS
    for key in keys:  # a KeySet iterates in key order, the sparse Jacobian's column order
        sym = gtsam.Symbol(key)
        c, k = sym.chr(), sym.index()
        if c in _STATE:
            if k >= n_states:
                raise NotAChainError(f"state {k} beyond the {n_states} states")
            off, d = _STATE[c]
            new.append(k * _NS + off + np.arange(d))
        elif _is_point3(values, key):
            new.append(base + 3 * anchors + np.arange(3))
            anchors += 1
        else:
            raise NotAChainError(f"unexpected key {gtsam.DefaultKeyFormatter(key)}")
    return np.concatenate(new), 3 * anchors


def _is_point3(values, key: int) -> bool:
    try:
        values.atPoint3(key)
    except RuntimeError:
        return False
    return True


def _blocks(i, j, v, n: int, na: int):
    """Scatter ``H``'s entries into the diagonal blocks, the super-diagonal blocks, the
    state-anchor border (sparse: a state sees few anchors) and the anchor block."""
    base = n * _NS
    D = np.zeros((n, _NS, _NS))
    Bk = np.zeros((max(n - 1, 0), _NS, _NS))
    Aa = np.zeros((na, na))
    si, sj = i // _NS, j // _NS
    st_i, st_j = i < base, j < base
    both = st_i & st_j
    if np.any(both & (np.abs(si - sj) > 1)):
        raise NotAChainError("a factor joins states that are not neighbours")
    m = both & (si == sj)
    np.add.at(D, (si[m], i[m] % _NS, j[m] % _NS), v[m])
    m = both & (sj == si + 1)
    np.add.at(Bk, (si[m], i[m] % _NS, j[m] % _NS), v[m])
    m = st_i & ~st_j
    C = sparse.csr_matrix((v[m], (i[m], j[m] - base)), shape=(base, na))  # sums duplicates
    m = ~st_i & ~st_j
    np.add.at(Aa, (i[m] - base, j[m] - base), v[m])
    return D, Bk, C, Aa


@njit(cache=True)
def _z_step(k, Linv, G, c_ptr, c_idx, c_val, Z_prev, na):
    """``Z_k = L_k^-1 (C_k - G_k-1^T Z_k-1)``, ``C_k`` from its CSR rows."""
    rhs = np.zeros((_NS, na))
    for r in range(_NS):
        for p in range(c_ptr[k * _NS + r], c_ptr[k * _NS + r + 1]):
            rhs[r, c_idx[p]] += c_val[p]
    if k > 0:
        rhs -= np.ascontiguousarray(G[k - 1].T) @ Z_prev
    return Linv[k] @ rhs


@njit(cache=True)
def _sweeps(D, Bk, c_ptr, c_idx, c_val, Aa, seg):
    """The sweeps (module docstring); the border ``C`` as CSR rows ``(c_ptr, c_idx,
    c_val)``, state by state. ``Z`` (15 x anchor dims per state: 148 MB for a 60 s CCD
    flight) is kept only at every ``seg``-th state; the backward sweep recomputes each
    segment's from there, by the same operations (the same bits), for one more forward
    pass of ``Z``: O(n / seg + seg) memory instead of O(n)."""
    n, na = D.shape[0], Aa.shape[0]
    Linv = np.empty_like(D)  # L_k^-1
    G = np.empty_like(Bk)
    n_seg = (n + seg - 1) // seg
    Zc = np.empty((n_seg, _NS, na))  # Z at each segment's first state
    Zk = np.zeros((_NS, na))
    S = Aa.copy()
    M = D[0].copy()
    for k in range(n):  # forward: block Cholesky, Z = L^-1 C, S = A - Z^T Z
        Linv[k] = np.linalg.inv(np.linalg.cholesky(M))
        Zk = _z_step(k, Linv, G, c_ptr, c_idx, c_val, Zk, na)
        if k % seg == 0:
            Zc[k // seg] = Zk
        S -= np.ascontiguousarray(Zk.T) @ Zk
        if k + 1 < n:
            G[k] = Linv[k] @ Bk[k]
            M = D[k + 1] - np.ascontiguousarray(G[k].T) @ G[k]
    sigma_L = np.zeros((na, na))
    if na > 0:
        sigma_L[:, :] = np.linalg.inv(S)
    out = np.empty_like(D)
    P = np.zeros((_NS, _NS))  # [T^-1]_k+1,k+1
    W = np.zeros((_NS, na))  # W_k+1
    Zs = np.empty((min(seg, n), _NS, na))  # one segment's Z
    for s in range(n_seg - 1, -1, -1):  # backward, segment by segment
        k0 = s * seg
        k1 = min(n, k0 + seg)
        Zs[0] = Zc[s]
        for k in range(k0 + 1, k1):
            Zs[k - k0] = _z_step(k, Linv, G, c_ptr, c_idx, c_val, Zs[k - k0 - 1], na)
        for k in range(k1 - 1, k0 - 1, -1):
            LinvT = np.ascontiguousarray(Linv[k].T)
            if k == n - 1:
                P = LinvT @ Linv[k]
                W = LinvT @ Zs[k - k0]
            else:
                K = LinvT @ G[k]
                P = LinvT @ Linv[k] + K @ P @ np.ascontiguousarray(K.T)
                W = LinvT @ (Zs[k - k0] - G[k] @ W)
            Sk = P + W @ sigma_L @ np.ascontiguousarray(W.T)
            out[k] = 0.5 * (Sk + Sk.T)
    return out
