"""The whole-body QP of :mod:`controllers.wholebody`: accelerations and corner forces.

Decision variables ``y = [qdd (nv); f (3 nc)]``, the generalised accelerations and a
world-frame force at each corner of each sole (the torques are eliminated through the
equations of motion, as TSID's acceleration-force formulation does)::

    M qdd + h = S^T tau + J_c^T f,   h = qfrc_bias - qfrc_passive,   S = [0 I]
    base rows:     M_u qdd - J_cu^T f = -h_u                      (6 equalities)
    joint rows:    -tau_max - h_a <= M_a qdd - J_ca^T f <= tau_max - h_a   (tau eliminated)
    feet:          J_foot qdd = -Jdot_foot v - k_foot J_foot v       (6 per foot)
    corners:       f_z >= 0,  |f_x|, |f_y| <= mu f_z                (linearised pyramid)

The objective is a weighted sum of squared task errors (see :class:`Targets`): the CM's
acceleration written through the contact forces (``m cdd = sum f + m g``, exact, no
Jacobian drift), the torso's pitch acceleration, the pelvis's roll and yaw
acceleration, the joints' posture accelerations, and small regularisers.  MuJoCo
writes ``M`` and the feet's and torso's Jacobians; one compiled Function
(:mod:`controllers.wholebody_data`) writes every entry of ``P``, ``q``, ``A``, ``l``,
``u`` in place, in the fixed sparsity pattern of the constraint matrix (structural:
from the kinematic tree), so the solver keeps its symbolic factorisation and is
warm-started from the last sample.  After the solve the six base accelerations are
recomputed from the base rows, so the returned ``(qdd, tau, f)`` satisfy all ``nv``
equations of motion to round-off, whatever the solver's tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controllers.wholebody_data import bind, post_function, qp_data_function
from lab.core.jit import Buffered

QP_SOLVERS = ("osqp", "clarabel")
INF = 1e30  # OSQP's infinity: a bound at or beyond it is no bound
# Warm-started from the last sample, no polishing (the base rows are redone), no Ruiz
# scaling (with it every matrix update re-scales the data before the refactorisation),
# and the step size adapted every 25 iterations, not by OSQP's timing rule, which
# refactorised mid-solve; docs/controllers/wholebody.md has the times of each.
OSQP_SETTINGS = {
    "verbose": False, "warm_starting": True, "polishing": False, "check_termination": 5,
    "rho": 0.1, "scaling": 0, "adaptive_rho_interval": 25,
}


@dataclass(frozen=True)
class Solution:
    """One solve: ``qdd`` (nv,), ``tau`` (nu,) [N m], corner forces ``forces_N``
    (nc, 3) in the world frame at the world points ``corners_m`` (nc, 3), the
    solver's ``status`` (0 solved, else the solver's own nonzero code) and
    ``iterations``."""

    qdd: np.ndarray
    tau: np.ndarray
    forces_N: np.ndarray
    corners_m: np.ndarray
    status: int
    iterations: int


@dataclass
class Targets:
    """What the tasks ask for, in the world frame: ``cm_acc`` (3,) [m/s^2],
    ``pitch_acc`` (torso pitch) and ``pelvis_acc`` (3,) [rad/s^2], of which the roll
    and yaw components are tracked, and ``joint_acc`` (nu,) [rad/s^2]."""

    cm_acc: np.ndarray
    pitch_acc: float
    pelvis_acc: np.ndarray
    joint_acc: np.ndarray


def _ancestor_dofs(m, body: int) -> np.ndarray:
    """The velocity indices of every joint between the world and ``body``."""
    dofs = []
    while body > 0:
        start, num = m.body_dofadr[body], m.body_dofnum[body]
        dofs.extend(range(start, start + num))
        body = m.body_parentid[body]
    return np.array(sorted(dofs), dtype=int)


def _mass_pattern(m) -> np.ndarray:
    """(nv, nv) bool: M[i, j] can be nonzero (i and j on one branch of the tree)."""
    nv = m.nv
    mask = np.eye(nv, dtype=bool)
    for i in range(nv):
        j = m.dof_parentid[i]
        while j >= 0:
            mask[i, j] = mask[j, i] = True
            j = m.dof_parentid[j]
    return mask


class ContactQP:
    """The QP of this module for one robot (a :class:`lab.core.humanoid.Humanoid`).

    Its acceleration variables ``qdofs`` are every dof; with ``arms_outside`` only the
    free base's and the joints' between the base and the soles or the torso (legs,
    torso), and every other joint (arms, head, grippers) follows its posture
    acceleration exactly: its rows of the equations of motion give its torque (no
    longer bounded by the QP) and its columns move to the right-hand sides.
    ``weights``: ``cm, pitch, pelvis, posture, reg_qdd, reg_force`` (multipliers of
    squared accelerations; forces enter the CM task divided by the mass).
    """

    def __init__(self, robot, *, solver="osqp", friction=0.7, sole_inset_m=0.0,
                 k_foot=20.0, weights=None, eps=1e-4, max_iter=4000, torso="torso_2_link",
                 arms_outside=False):
        if solver not in QP_SOLVERS:
            raise ValueError(f"qp_solver = {solver!r} is not allowed: choose one of {QP_SOLVERS}")
        m = robot.mj
        self.m, self.nv, self.nu = m, m.nv, m.nu
        self.nb = nb = m.nv - m.nu
        if not np.array_equal(robot.actuated_dofs, np.arange(nb, m.nv)):
            raise ValueError("robot is not allowed: every joint dof after the free base "
                             "must carry one motor, in order")
        w = {"cm": 1.0, "pitch": 1e-2, "pelvis": 1.0, "posture": 1e-2,
             "reg_qdd": 1e-6, "reg_force": 1e-8}
        unknown = sorted(set(weights or {}) - set(w))
        if unknown:
            raise ValueError(f"unknown weight(s) {unknown}; allowed: {', '.join(w)}")
        w.update(weights or {})
        self.w = w
        self.solver, self.eps, self.max_iter = solver, float(eps), int(max_iter)
        self.mu, self.k_foot = float(friction), float(k_foot)
        self.mass = float(m.body_subtreemass[0])
        self.g = -float(m.opt.gravity[2])
        self.tau_max = robot.effort_Nm
        soles = robot.sole_corners_local(sole_inset_m)
        self.feet = [b for b, _ in soles]
        self.corner_body = np.concatenate([[b] * len(c) for b, c in soles]).astype(int)
        self.corners_local = np.vstack([c for _, c in soles])
        self.nc = nc = len(self.corners_local)
        self.torso = m.body(torso).id
        self.torso_dofs = _ancestor_dofs(m, self.torso)
        qd = set(range(nb)) | set(self.torso_dofs.tolist())
        for b in self.feet:
            qd |= set(_ancestor_dofs(m, b).tolist())
        if not arms_outside:
            qd = set(range(m.nv))
        self.qdofs = qd = np.array(sorted(qd), dtype=int)
        self.pdofs = np.array([i for i in range(m.nv) if i not in set(qd)], dtype=int)
        nq, nf = len(qd), 3 * nc
        self.nqdd, self.n = nq, nq + nf
        n = self.n
        self.r_feet = nq  # first row of the feet block (rows 0:nq are the EoM rows)
        self.r_fric = nq + 6 * len(self.feet)
        self.nrows = self.r_fric + 5 * nc
        pos = {dof: i for i, dof in enumerate(qd)}
        self.torso_cols = np.array([pos[i] for i in self.torso_dofs])
        self.joint_cols = np.arange(nb, nq)  # actuated among the variables
        self.joint_of_col = qd[nb:] - nb  # their actuator index

        # --- the sparsity pattern of A ([M_qq, -Jc_q^T]; feet; friction) ------------
        A_mask = np.zeros((self.nrows, n), dtype=bool)
        A_mask[:nq, :nq] = _mass_pattern(m)[np.ix_(qd, qd)]
        for c in range(nc):
            dofs = [pos[i] for i in _ancestor_dofs(m, self.corner_body[c])]
            A_mask[np.ix_(dofs, nq + 3 * c + np.arange(3))] = True
        for k, b in enumerate(self.feet):
            dofs = [pos[i] for i in _ancestor_dofs(m, b)]
            A_mask[np.ix_(self.r_feet + 6 * k + np.arange(6), dofs)] = True
        self.A = np.zeros((self.nrows, n))
        self.l = np.zeros(self.nrows)
        self.u = np.zeros(self.nrows)
        r = self.r_fric
        for c in range(nc):
            fx, fy, fz = nq + 3 * c, nq + 3 * c + 1, nq + 3 * c + 2
            self.A[r, fz] = 1.0  # f_z >= 0
            self.A[r + 1, [fx, fz]] = (1.0, -self.mu)  # f_x - mu f_z <= 0
            self.A[r + 2, [fx, fz]] = (-1.0, -self.mu)
            self.A[r + 3, [fy, fz]] = (1.0, -self.mu)
            self.A[r + 4, [fy, fz]] = (-1.0, -self.mu)
            self.l[r : r + 5] = (0.0, -INF, -INF, -INF, -INF)
            self.u[r : r + 5] = (INF, 0.0, 0.0, 0.0, 0.0)
            r += 5
        A_mask[self.r_fric :] |= self.A[self.r_fric :] != 0
        self.A_idx = _csc_order(A_mask)
        # Every entry of A in CSC order comes from one place of one flat vector
        # [M (nv^2); corner Jacobians (nc 3 nv); the feet's (6 nv each); the constant
        # friction rows]: Ax = sign * buf[src] (controllers.wholebody_data).
        nfeet = len(self.feet)
        o_J = m.nv * m.nv
        o_F = o_J + 3 * nc * m.nv
        o_C = o_F + 6 * nfeet * m.nv
        rows, cols = self.A_idx[0], self.A_idx[1]
        src = np.empty(len(rows), dtype=np.int64)
        sign = np.ones(len(rows))
        const = []
        for i, (r, c) in enumerate(zip(rows, cols)):
            if r < nq and c < nq:
                src[i] = qd[r] * m.nv + qd[c]
            elif r < nq:
                src[i], sign[i] = o_J + (c - nq) * m.nv + qd[r], -1.0
            elif r < self.r_fric:
                src[i] = o_F + (r - nq) * m.nv + qd[c]
            else:
                src[i] = o_C + len(const)
                const.append(self.A[r, c])
        self._src, self._sign, self._const = src, sign, np.array(const)

        # --- the cost: constant part, and the pattern of the part that moves --------
        P = np.zeros((n, n))
        P[np.arange(nq), np.arange(nq)] = w["reg_qdd"]
        P[self.joint_cols, self.joint_cols] += w["posture"]
        self.G = np.tile(np.eye(3), (1, nc)) / self.mass  # sum of the corner forces / mass
        P[nq:, nq:] = w["cm"] * self.G.T @ self.G + w["reg_force"] * np.eye(nf)
        P_mask = P != 0
        P_mask[np.ix_(self.torso_cols, self.torso_cols)] = True
        P_mask[3:6, 3:6] = True
        self.P_idx = _csc_order(np.triu(P_mask))
        # P's upper triangle in CSC order is the constant part plus two moving blocks,
        # each added at fixed places: the pitch task's (torso columns) and the pelvis's
        # (base rotation, 3:6); `_pitch_at`/`_pelvis_at` index the block's flattened
        # outer product, `_pitch_to`/`_pelvis_to` the entries of Px they add to.
        self.Px_const = P[self.P_idx[0], self.P_idx[1]]
        self.Px = np.zeros_like(self.Px_const)
        place = {(r, c): k for k, (r, c) in enumerate(zip(self.P_idx[0], self.P_idx[1]))}
        tc, nt = self.torso_cols, len(self.torso_cols)
        at = [(a, b) for a in range(nt) for b in range(nt) if tc[a] <= tc[b]]
        self._pitch_at = np.array([a * nt + b for a, b in at])
        self._pitch_to = np.array([place[tc[a], tc[b]] for a, b in at])
        at = [(a, b) for a in range(3) for b in range(3) if a <= b]
        self._pelvis_at = np.array([a * 3 + b for a, b in at])
        self._pelvis_to = np.array([place[3 + a, 3 + b] for a, b in at])
        self.q = np.zeros(n)
        self.Ax = np.zeros(len(self._src))

        # --- written by MuJoCo (inputs of the data Function) and by it (outputs) -----
        self.M = np.zeros((m.nv, m.nv))
        self.JF = np.zeros((nfeet, 6, m.nv))  # each foot's [Jp; Jr]
        self.JD = np.zeros((nfeet, 6, m.nv))  # each foot's [Jp'; Jr']
        self.jr, self.jrd = np.zeros((3, m.nv)), np.zeros((3, m.nv))  # the torso's
        self.targets = np.zeros(7 + self.nu)  # [cm_acc; pitch_acc; pelvis_acc; joint_acc]
        self.Jc = np.zeros((nc, 3, m.nv))  # each corner's point Jacobian
        self.corners = np.zeros((nc, 3))
        self.h = np.zeros(m.nv)
        self._backend = None
        self._data_fn = qp_data_function(self, m.nbody)
        self._y = np.zeros(n)
        self._post = Buffered(post_function(self), {0: self._y, 1: self.M.reshape(-1),
                                                    2: self.h, 3: self.Jc.reshape(-1),
                                                    4: self.targets})
        self._data_call, self._bound_to = None, None
        import mujoco

        self._mj = mujoco

    # --- assembly -----------------------------------------------------------------
    def assemble(self, d, targets: Targets | None = None) -> None:
        """Write P, q, A, l, u for the state in ``d`` (kinematics, ``M``, ``qfrc_bias``,
        ``qfrc_passive`` and ``cvel`` already computed on it): MuJoCo's Jacobians, then
        one call of the compiled data Function (:mod:`controllers.wholebody_data`).
        ``targets`` None: the ones already written in ``self.targets``."""
        mujoco, m = self._mj, self.m
        if self._bound_to is not d:  # bound to this MjData's arrays, once
            self._data_call, self._bound_to = bind(self._data_fn, self, d), d
        mujoco.mj_fullM(m, d, self.M)
        for k, b in enumerate(self.feet):
            JF, JD = self.JF[k], self.JD[k]
            mujoco.mj_jacBody(m, d, JF[:3], JF[3:], b)
            mujoco.mj_jacDot(m, d, JD[:3], JD[3:], d.xpos[b], b)
        mujoco.mj_jacBody(m, d, None, self.jr, self.torso)
        mujoco.mj_jacDot(m, d, None, self.jrd, d.xpos[self.torso], self.torso)
        if targets is not None:
            tg = self.targets
            tg[0:3] = targets.cm_acc
            tg[3] = targets.pitch_acc
            tg[4:7] = targets.pelvis_acc
            tg[7:] = targets.joint_acc
        self._data_call()

    def solve(self, d, targets: Targets | None = None) -> Solution:
        """Assemble and solve (``targets`` as in :meth:`assemble`); a failed solve gives
        ``status != 0`` and zero arrays."""
        self.assemble(d, targets)
        Px, Ax = self.Px, self.Ax
        if self.solver == "osqp":
            y, status, iters = self._solve_osqp(Px, Ax)
        else:
            y, status, iters = self._solve_clarabel(Px, Ax)
        if status != 0 or not np.isfinite(y).all():
            return Solution(np.zeros(self.nv), np.zeros(self.nu), np.zeros((self.nc, 3)),
                            self.corners.copy(), status or -1, iters)
        self._y[:] = y
        self._post()  # the base rows again, exactly (controllers.wholebody_data.post_function)
        qdd, tau, f = self._post.res
        return Solution(qdd.copy(), tau.copy(), f.reshape(-1, 3).copy(), self.corners.copy(), 0,
                        iters)

    def reset(self) -> None:
        """Forget the solver's state (warm start, adapted step size): the next solve
        sets the problem up afresh, so that a trial does not depend on the one before."""
        self._backend = None

    # --- back-ends ----------------------------------------------------------------
    def _solve_osqp(self, Px, Ax):
        import osqp
        from scipy import sparse

        if self._backend is None:
            P = sparse.csc_matrix((Px, self.P_idx[2], self.P_idx[3]), shape=(self.n, self.n))
            A = sparse.csc_matrix((Ax, self.A_idx[2], self.A_idx[3]), shape=(self.nrows, self.n))
            prob = osqp.OSQP()
            prob.setup(P, self.q, A, self.l, self.u, eps_abs=self.eps, eps_rel=self.eps,
                       max_iter=self.max_iter, **OSQP_SETTINGS)
            self._backend = prob
            return self._osqp_result(self._backend.solve(raise_error=False))
        # The extension's solver directly where there is one: the wrapper's update()
        # re-clips the bounds and caches copies, its solve() copies every info field
        # into a namespace (together 50-150 us a call here).
        core = getattr(self._backend, "_solver", None)
        if core is None:
            self._backend.update(q=self.q, l=self.l, u=self.u, Px=Px, Ax=Ax)
            return self._osqp_result(self._backend.solve(raise_error=False))
        core.update_data_vec(q=self.q, l=self.l, u=self.u)
        core.update_data_mat(P_x=Px, P_i=None, A_x=Ax, A_i=None)
        core.solve()
        info, x = core.info, core.solution.x
        ok = info.status_val in (1, 2)  # solved (2: to a reduced accuracy)
        return np.array(x), 0 if ok else int(info.status_val), int(info.iter)

    @staticmethod
    def _osqp_result(res):
        info, x = res.info, res.x
        ok = info.status_val in (1, 2)  # solved (2: to a reduced accuracy)
        return np.array(x), 0 if ok else int(info.status_val), int(info.iter)

    def _solve_clarabel(self, Px, Ax):
        import clarabel
        from scipy import sparse

        P = sparse.csc_matrix((Px, self.P_idx[2], self.P_idx[3]), shape=(self.n, self.n))
        A = sparse.csc_matrix((Ax, self.A_idx[2], self.A_idx[3]), shape=(self.nrows, self.n))
        eq = self.l == self.u
        up = ~eq & (self.u < INF)
        lo = ~eq & (self.l > -INF)
        Ac = sparse.vstack([A[eq], A[up], -A[lo]], format="csc")
        b = np.concatenate([self.u[eq], self.u[up], -self.l[lo]])
        cones = [clarabel.ZeroConeT(int(eq.sum())),
                 clarabel.NonnegativeConeT(int(up.sum() + lo.sum()))]
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = self.eps * 1e-3
        sol = clarabel.DefaultSolver(P, self.q, Ac, b, cones, settings).solve()
        ok = str(sol.status) in ("Solved", "AlmostSolved")
        return np.asarray(sol.x), 0 if ok else 1, int(sol.iterations)


def _csc_order(mask: np.ndarray):
    """(rows, cols, indices, indptr) of the True entries of ``mask`` in CSC order."""
    cols, rows = np.nonzero(mask.T)
    indptr = np.concatenate([[0], np.cumsum(mask.sum(axis=0))])
    return rows, cols, rows.astype(np.int64), indptr.astype(np.int64)
