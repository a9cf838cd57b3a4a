"""IPOPT's derivatives for the spline transcription, assembled point by point.

Every path row at a constraint point of interval ``k`` depends only on that interval's
own variables ``w_k = (q_k, v_k, c_k2, .., c_kp)`` (the polynomial of
:func:`lab.trajopt.transcription.poly` is linear in them).  So the constraint Jacobian
is one small block per point and the Lagrangian's Hessian a sum of blocks::

    J_i = dg(w_k, s_i)/dw_k,      H = sum_i E_k^T d2(lam_i^T g(w_k, s_i))/dw_k^2 E_k

with ``E_k`` selecting ``w_k``.  :func:`point_derivatives` writes ``g``, ``J_i`` and the
upper triangle of the Hessian block of one point as SX functions of ``(w_k, lam_i, s)``,
compiled once per program; :func:`scatter` and :func:`assemble` place the mapped blocks
into the global sparse matrices (:class:`lab.analysis.recovery.RecoveryNLP` builds
IPOPT's ``jac_g`` and ``hess_lag`` from them); CasADi's own MX derivatives of the
mapped rows give the same matrices, much slower (docs/atlas.md, Speed).  Like
:mod:`lab.core.models`, a builder: symbols are made here.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import scipy.sparse as sp

from lab.core.jit import compile_function, forget_at_exit
from lab.trajopt.transcription import poly

_CACHE: dict = {}  # the compiled point functions of the last few programs
_KEPT = 8
forget_at_exit(_CACHE)  # dropped before the JIT folder is removed at exit


def point_derivatives(path_fn, nf, degree, h, S) -> dict:
    """The rows ``g(w_k, s)`` of one constraint point at local time ``s`` of an
    interval with variables ``w_k``, their Jacobian and the upper triangle of
    ``d2(lam^T g)/dw_k^2`` (nonzeros as vectors, their patterns beside), compiled
    with ``-O0`` (``-O1`` costs more compile time than it saves over a solve, see
    docs/performance.md); cached by the functions themselves."""
    wk, s, Sd = ca.SX.sym("w", (degree + 1) * nf), ca.SX.sym("s"), ca.DM(S)
    parts = [wk[i * nf : (i + 1) * nf] for i in range(degree + 1)]
    q, v, a = poly(parts[0], parts[1], parts[2:], h, s)
    g = path_fn(ca.mtimes(Sd, q), ca.mtimes(Sd, v), ca.mtimes(Sd, a))
    key = ca.Function("g", [wk, s], [g]).serialize()
    if key not in _CACHE:
        while len(_CACHE) >= _KEPT:  # the oldest goes
            _CACHE.pop(next(iter(_CACHE)))
        lam = ca.SX.sym("lam", g.size1())
        J = ca.jacobian(g, wk)
        H = ca.triu(ca.hessian(ca.dot(lam, g), wk)[0])
        jv, hv = ca.vertcat(*J.nonzeros()), ca.vertcat(*H.nonzeros())
        _CACHE[key] = {
            "g": compile_function(
                "point_g", [wk, s], [g], ["w", "s"], ["g"], "-O0", differentiable=True
            ),
            "jac": compile_function("point_jac", [wk, s], [jv], ["w", "s"], ["jac"], "-O0"),
            "hess": compile_function(
                "point_hess", [wk, lam, s], [hv], ["w", "lam", "s"], ["hess"], "-O0"
            ),
            "jac_sparsity": J.sparsity(),
            "hess_sparsity": H.sparsity(),
        }
    return _CACHE[key]


def _csc_order(rows, cols, nrow, ncol):
    """The CSC pattern of the (row, col) pairs and, for each pair, the index of the
    stored entry it lands on."""
    rows, cols = np.asarray(rows), np.asarray(cols)
    pattern = sp.csc_matrix((np.ones(len(rows)), (rows, cols)), shape=(nrow, ncol))
    pattern.sum_duplicates()
    pattern.sort_indices()
    sparsity = ca.Sparsity(nrow, ncol, pattern.indptr.tolist(), pattern.indices.tolist())
    # stored entry of each pair: its column's first entry + its row's rank in the column
    lookup = sp.csc_matrix(
        (np.arange(pattern.nnz) + 1, pattern.indices, pattern.indptr), shape=(nrow, ncol)
    )
    entry = np.asarray(lookup[rows, cols]).ravel() - 1
    return sparsity, entry


def scatter(values, rows, cols, nrow, ncol):
    """The sparse (nrow, ncol) MX with ``values[i]`` at ``(rows[i], cols[i])`` (no
    two pairs alike)."""
    sparsity, entry = _csc_order(rows, cols, nrow, ncol)
    perm = np.empty(len(entry), dtype=int)
    perm[entry] = np.arange(len(entry))
    return ca.MX(sparsity, values[perm.tolist()])


def assemble(values, rows, cols, n):
    """The sparse (n, n) MX that sums ``values[i]`` into ``(rows[i], cols[i])``."""
    sparsity, entry = _csc_order(rows, cols, n, n)
    A = sp.csc_matrix(
        (np.ones(len(entry)), (entry, np.arange(len(entry)))), shape=(sparsity.nnz(), len(entry))
    )
    A_dm = ca.DM(ca.Sparsity(A.shape[0], A.shape[1], A.indptr.tolist(), A.indices.tolist()), A.data)
    return ca.MX(sparsity, ca.mtimes(A_dm, values))
