"""The Gauss-Newton QP of the shooting transcription (:mod:`lab.trajopt.shooting`) and
its back-ends.

The plan ``z = [x_0; u_0; x_1; u_1; ..; x_N]`` (torques in units of
``TORQUE_SCALE_NM``, slacks of ``SLACK_SCALE``) and a state ``x0`` give the QP in the
step ``dz``::

    minimise   1/2 dz' H dz + g' dz,   H = Hc + lm_damping I,   g = Hc z + gc
    subject to lba <= A dz <= uba,     lbx <= dz <= ubx

with ``Hc`` the cost's constant (Gauss-Newton, exact) Hessian ``2 w_k Q``, ``2 w_k R``
(``w_k = h_k / period_s``), ``2 P`` at the end, times ``COST_SCALE``, ``gc`` the slack
penalties, ``A`` the stage Jacobians ``[J_k, -I]``, the rows' bounds (gaps = 0, path
rows >= 0) and the variables' (the start fixed at ``x0``, the hip limit, the ankle's
range, slacks >= 0) moved by ``z``.  ``casadi.conic`` solves it; a step counts only if
it meets these rows and bounds to ``QP_FEASIBILITY_TOL``.  Back-end options and their
measured effect: ``docs/controllers/nmpc_rt.md``.
"""

from __future__ import annotations

import weakref

import casadi as ca
import numpy as np
import scipy.sparse

from lab.core.jit import Buffered, compile_function
from lab.trajopt.shooting import TORQUE_SCALE_NM, pieces, stage_functions

QP_SOLVERS = ("hpipm", "fatrop", "qrqp", "osqp")
COST_SCALE = 1e-6  # the cost's weights (Q ~ 1e6, R ~ 1e2 per (N m)^2) brought to ~1
# a QP step is accepted if it meets its linearised rows and bounds to this (scaled
# units: HPIPM's steps meet them to ~1e-8, OSQP's to ~1e-5 at its default tolerances)
QP_FEASIBILITY_TOL = 1e-4
# HPIPM's exit tolerances (stationarity, equalities, inequalities, complementarity;
# scaled units) and initial barrier parameter (docs/controllers/nmpc_rt.md)
HPIPM_OPTIONS = {
    "res_g_max": 1e-5,
    "res_b_max": 1e-6,
    "res_d_max": 1e-6,
    "res_m_max": 1e-6,
    "mu0": 100.0,
}

_QP_DATA: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # model -> {constants: fn}


def conic_options(qp_solver: str, qp_max_iter: int, N: int, nx: int, nu: int, nr: int) -> dict:
    """``casadi.conic`` options of a back-end (HPIPM gets the OCP structure and
    ``inf = 1e3``: at its default 1e8 every QP ran into its iteration limit)."""
    if qp_solver not in QP_SOLVERS:
        raise ValueError(f"qp_solver = {qp_solver!r} is not allowed: choose one of {QP_SOLVERS}")
    struct = dict(N=N, nx=[nx] * (N + 1), nu=[nu] * N + [0], ng=[nr] * N + [0])
    if qp_solver == "hpipm":
        hp = {"iter_max": int(qp_max_iter), "mode": "speed", **HPIPM_OPTIONS}
        opts = dict(struct, inf=1e3, hpipm=hp)
    elif qp_solver == "fatrop":
        opts = dict(struct, structure_detection="manual", fatrop={"max_iter": int(qp_max_iter)})
    elif qp_solver == "qrqp":
        quiet = dict(print_iter=False, print_header=False, print_info=False)
        opts = dict(max_iter=int(qp_max_iter), **quiet)
    else:
        opts = dict(osqp={"max_iter": 40 * int(qp_max_iter), "verbose": False, "polish": True})
    opts["error_on_fail"] = False
    return opts


class ShootingQP:
    """The QP of the module docstring for ``model`` on the grid ``h`` (``steps`` RK4
    substeps per interval), path-row parameters ``p``, cost ``Q, R, P`` per
    ``period_s``, and the limits; :meth:`step` solves it about a plan.

    ``data`` (the compiled ``qp_data(z, x0) -> (g, a, lba, uba, lbx, ubx)``, shared by
    the QPs that bake in the same constants), ``solver`` (the conic), ``H`` and the
    index maps ``x_idx`` (N + 1, nx), ``u_idx`` (N, nu) into ``z`` are public for tests.
    """

    def __init__(
        self, model, h, steps, p, Q, R, P, *, period_s, slack_penalty, lm_damping,
        torque_limit_Nm, ankle_edge_rad, qp_solver, qp_max_iter,
    ):  # fmt: skip
        n, nx = model.nq, model.nx
        N = len(h)
        nu = n + 2
        nr = pieces(model)["n_rows"]
        self.n, self.nx, self.nu, self.n_rows, self.intervals = n, nx, nu, nr, N
        self.nz, self.ng = N * (nx + nu) + nx, N * (nx + nr)
        self._stages = stage_functions(model, h, steps)
        self._p = np.asarray(p, dtype=float)
        self._a_sparsity, self._a_perm = self._jacobian_pattern()
        # the Gauss-Newton Hessian of the cost in the scaled variables (torques / 100 N m)
        Hc = np.zeros((self.nz, self.nz))
        gc = np.zeros(self.nz)
        for k in range(N):
            i = k * (nx + nu)
            w = h[k] / period_s
            Hc[i : i + nx, i : i + nx] = 2 * w * Q
            Hc[i + nx : i + nx + n, i + nx : i + nx + n] = 2 * w * TORQUE_SCALE_NM**2 * R
            gc[i + nx + n : i + nx + n + 2] = slack_penalty
        i = N * (nx + nu)
        Hc[i:, i:] = 2 * P
        Hc[: self.nz, : self.nz] *= COST_SCALE
        self._Hc, self._gc = Hc, gc
        self.H = ca.sparsify(ca.DM(Hc + lm_damping * np.eye(self.nz)))
        # bounds of the decision variables (physical limits, scaled) and of the rows
        lbz = np.full(self.nz, -np.inf)
        ubz = np.full(self.nz, np.inf)
        for k in range(N):
            i = k * (nx + nu) + nx
            lbz[i + 1 : i + n] = -torque_limit_Nm / TORQUE_SCALE_NM
            ubz[i + 1 : i + n] = torque_limit_Nm / TORQUE_SCALE_NM
            lbz[i + n : i + n + 2] = 0.0
            lbz[i + nu] = -ankle_edge_rad  # the ankle at k + 1
            ubz[i + nu] = ankle_edge_rad
        self._lbz, self._ubz = lbz, ubz
        # per interval: the gap (= 0) and the path rows (>= 0)
        self._lbg = np.tile(np.zeros(nx + nr), N)
        self._ubg = np.tile(np.r_[np.zeros(nx), np.full(nr, np.inf)], N)
        self.x_idx = np.array(
            [k * (nx + nu) + j for k in range(N + 1) for j in range(nx)]
        ).reshape(N + 1, nx)
        self.u_idx = np.array(
            [k * (nx + nu) + nx + j for k in range(N) for j in range(nu)]
        ).reshape(N, nu)
        # the QP data's compilation (seconds) is shared by the QPs that bake in the same
        # grid, cost and bounds (a study's cases, a test module's)
        key = tuple(
            np.asarray(v).tobytes()
            for v in (h, steps, self._p, Hc, gc, lbz, ubz, self._lbg, self._ubg)
        )
        by_key = _QP_DATA.setdefault(model, {})
        if key not in by_key:
            by_key[key] = self._build_data()
        self.data = by_key[key]
        qp = {"h": self.H.sparsity(), "a": self._a_sparsity}
        opts = conic_options(qp_solver, qp_max_iter, N, nx, nu, nr)
        self.solver = ca.conic("nmpc_rt_qp", qp_solver, qp, opts)
        # the per-sample calls, in place: z, x0 -> QP data -> the QP (its step in
        # self.dz) -> the step's violation
        self._qd = Buffered(self.data)
        H_nz = np.asarray(self.H.nonzeros(), dtype=float)
        qp_args = {0: H_nz, **{1 + i: r for i, r in enumerate(self._qd.res)}}
        self._qpb = Buffered(self.solver, qp_args, rebind=True)
        self.dz = self._qpb.res[0]
        grad, a, lba, uba, lbx, ubx = self._qd.res
        bound = dict(enumerate((a, self.dz, lba, uba, lbx, ubx)))
        self._viol = Buffered(self._build_violation(), bound)
        self._stats_held = None

    def _jacobian_pattern(self):
        """The constraint Jacobian's sparsity (stage blocks ``[J_k, -I]``) and, for each
        of its nonzeros in CasADi's (column-major) order, where it comes from in
        ``[vec(J_all); -1]``."""
        N, nx, nu = self.intervals, self.nx, self.nu
        nr = nx + self.n_rows
        rows, cols, src = [], [], []
        for k in range(N):
            r0, c0 = k * nr, k * (nx + nu)
            for j in range(nx + nu):
                for i in range(nr):
                    rows.append(r0 + i)
                    cols.append(c0 + j)
                    src.append((k * (nx + nu) + j) * nr + i)
            for i in range(nx):
                rows.append(r0 + i)
                cols.append(c0 + nx + nu + i)
                src.append(N * (nx + nu) * nr)  # the constant -1
        M = scipy.sparse.csc_matrix(
            (np.arange(1, len(rows) + 1, dtype=float), (rows, cols)), shape=(self.ng, self.nz)
        )
        M.sort_indices()
        perm = np.asarray(src)[M.data.astype(int) - 1]
        sp = ca.Sparsity(self.ng, self.nz, M.indptr.tolist(), M.indices.tolist())
        return sp, perm

    def _build_data(self) -> ca.Function:
        """``qp_data(z, x0) -> (g, a, lba, uba, lbx, ubx)`` in one call (so that no
        large array crosses into Python), compiled whole."""
        N, nx, nu = self.intervals, self.nx, self.nu
        z = ca.MX.sym("z", self.nz)
        x0 = ca.MX.sym("x0", nx)
        W = ca.reshape(z[: N * (nx + nu)], nx + nu, N)  # column k: [x_k; u_k]
        Xs, Us, xN = W[:nx, :], W[nx:, :], z[N * (nx + nu) :]
        Y, J = self._stages(Xs, Us, ca.DM(self._p))
        gaps = Y[:nx, :] - ca.horzcat(Xs[:, 1:], xN)
        g = ca.vec(ca.vertcat(gaps, Y[nx:, :]))
        vals = ca.vertcat(ca.vec(J), -1.0)
        a = ca.MX(self._a_sparsity, vals[self._a_perm.tolist()])
        grad = ca.mtimes(ca.sparsify(ca.DM(self._Hc)), z) + ca.DM(self._gc)
        lbz, ubz = ca.DM(self._lbz), ca.DM(self._ubz)
        lbx = ca.vertcat(x0 - z[:nx], lbz[nx:] - z[nx:])
        ubx = ca.vertcat(x0 - z[:nx], ubz[nx:] - z[nx:])
        return compile_function(
            "nmpc_rt_qp_data",
            [z, x0],
            [grad, a, ca.DM(self._lbg) - g, ca.DM(self._ubg) - g, lbx, ubx],
            ["z", "x0"],
            ["g", "a", "lba", "uba", "lbx", "ubx"],
        )

    def _build_violation(self) -> ca.Function:
        """``violation(a, dz, lba, uba, lbx, ubx)``: how far the step ``dz`` is outside
        ``lba <= a dz <= uba`` and ``lbx <= dz <= ubx`` (0 if inside)."""
        a = ca.MX.sym("a", self._a_sparsity)
        dz = ca.MX.sym("dz", self.nz)
        lba, uba = ca.MX.sym("lba", self.ng), ca.MX.sym("uba", self.ng)
        lbx, ubx = ca.MX.sym("lbx", self.nz), ca.MX.sym("ubx", self.nz)
        r = ca.mtimes(a, dz)
        v = ca.vertcat(lba - r, r - uba, lbx - dz, dz - ubx, 0)
        return ca.Function(
            "nmpc_rt_violation",
            [a, dz, lba, uba, lbx, ubx],
            [ca.mmax(v)],
            ["a", "dz", "lba", "uba", "lbx", "ubx"],
            ["violation"],
        )

    def solve(self):
        """The conic on the QP data last evaluated, its step into ``dz``: ``(the
        back-end's success flag, its iteration count or -1)``."""
        self._qpb()
        stats = self._qpb.stats()
        return bool(stats.get("success", False)), int(stats.get("iter_count", -1))

    def stats(self) -> dict:
        """The back-end's statistics of its last solve."""
        return self._qpb.stats()

    def step(self, z: np.ndarray, x0: np.ndarray):
        """One Gauss-Newton step about the plan ``z`` for the state ``x0``: ``(dz, ok,
        QP iterations)`` (``dz`` None and iterations -1 if the back-end raised)."""
        self._qd.args[0][:] = z
        self._qd.args[1][:] = x0
        try:
            self._qd()
            ok, it = self.solve()
        except RuntimeError:
            return None, False, -1
        dz = self.dz.copy()
        # a back-end's own success flag is not trusted alone (fatrop's said success
        # with a wrong step): the step must meet the QP's constraints
        self._viol()
        ok = ok and np.isfinite(dz).all() and self._viol.res[0][0] <= QP_FEASIBILITY_TOL
        return dz, bool(ok), it

    def hold_stats_keys(self) -> None:
        """Keep the keys of the back-end's statistics referenced: CasADi interns each
        key of a stats dict it builds, and a key no object holds leaves a dead entry in
        CPython's table of interned strings, whose rebuild inside a sample is an
        overrun (docs/controllers/nmpc_rt.md).  Call after a first solve."""
        self._stats_held = self._qpb.stats()
