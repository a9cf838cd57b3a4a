"""The compiled data of the whole-body QP against a second, dense implementation of the
equations of :mod:`controllers.wholebody_qp` written here in numpy, with the corners'
point Jacobians from MuJoCo's own ``mj_jac``: the objective ``y'P y / 2 + q'y`` as a
sum of weighted squared tasks ``sum w |J y - b|^2 / 2`` (so ``P = sum w J^T J``,
``q = -sum w J^T b``), the constraint rows as written in the module docstring."""

import math

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from controllers.wholebody_qp import INF, ContactQP, Targets  # noqa: E402
from lab.core.humanoid import talos  # noqa: E402

FRICTION = 0.7


@pytest.fixture(scope="module")
def robot():
    return talos()


def state_data(robot, seed):
    """MjData at the rest posture perturbed, with random velocities, computed as the
    whole-body controller computes it before assembling."""
    rng = np.random.default_rng(seed)
    m = robot.mj
    d = mujoco.MjData(m)
    x = robot.rest_state.copy()
    x[7 : m.nq] += rng.uniform(-0.1, 0.1, m.nq - 7)
    half = rng.uniform(-0.05, 0.05, 3)
    quat = np.array([1.0, *half])
    x[3:7] = quat / np.linalg.norm(quat)
    d.qpos[:] = x[: m.nq]
    d.qvel[:] = rng.normal(0.0, 0.5, m.nv)
    for fn in (mujoco.mj_kinematics, mujoco.mj_comPos, mujoco.mj_crb, mujoco.mj_comVel,
               mujoco.mj_passive):
        fn(m, d)
    mujoco.mj_rne(m, d, 0, d.qfrc_bias)
    return d, rng


def dense(qp, d, targets):
    """(P, q, A, l, u, corners) of the QP, from the docstring's equations."""
    m, nv, nb, nq, nc = qp.m, qp.nv, qp.nb, qp.nqdd, qp.nc
    qd, pd, w = qp.qdofs, qp.pdofs, qp.w
    M = np.zeros((nv, nv))
    mujoco.mj_fullM(m, d, M)
    h = d.qfrc_bias - d.qfrc_passive
    hq = h[qd] + M[np.ix_(qd, pd)] @ targets.joint_acc[pd - nb]
    corners, Jc = [], []
    for c in range(nc):
        b = qp.corner_body[c]
        p = d.xpos[b] + d.xmat[b].reshape(3, 3) @ qp.corners_local[c]
        jp = np.zeros((3, nv))
        mujoco.mj_jac(m, d, jp, None, p, b)
        corners.append(p)
        Jc.append(jp)
    Jc = np.vstack(Jc)  # (3 nc, nv)
    n = nq + 3 * nc
    rows, lo, hi = [], [], []
    eom = np.hstack([M[np.ix_(qd, qd)], -Jc[:, qd].T])
    tmax = qp.tau_max[qd[nb:] - nb]
    rows.append(eom)
    lo += [*-hq[:nb], *(-tmax - hq[nb:])]
    hi += [*-hq[:nb], *(tmax - hq[nb:])]
    for b in qp.feet:
        J, Jd = np.zeros((6, nv)), np.zeros((6, nv))
        mujoco.mj_jacBody(m, d, J[:3], J[3:], b)
        mujoco.mj_jacDot(m, d, Jd[:3], Jd[3:], d.xpos[b], b)
        rows.append(np.hstack([J[:, qd], np.zeros((6, 3 * nc))]))
        rhs = -(Jd + qp.k_foot * J) @ d.qvel
        lo += list(rhs)
        hi += list(rhs)
    for c in range(nc):  # f_z >= 0, |f_x|, |f_y| <= mu f_z
        F = np.zeros((5, n))
        fx, fy, fz = nq + 3 * c, nq + 3 * c + 1, nq + 3 * c + 2
        F[0, fz] = 1.0
        F[1, [fx, fz]], F[2, [fx, fz]] = (1.0, -qp.mu), (-1.0, -qp.mu)
        F[3, [fy, fz]], F[4, [fy, fz]] = (1.0, -qp.mu), (-1.0, -qp.mu)
        rows.append(F)
        lo += [0.0, -INF, -INF, -INF, -INF]
        hi += [INF, 0.0, 0.0, 0.0, 0.0]
    # tasks (J y ~ b, weight w)
    tasks = []
    G = np.zeros((3, n))
    G[:, nq:] = np.tile(np.eye(3), nc) / qp.mass
    tasks.append((w["cm"], G, targets.cm_acc + [0.0, 0.0, qp.g]))
    t = qp.torso
    z = d.xmat[t].reshape(3, 3)[:, 2]
    nz = z[0] ** 2 + z[2] ** 2
    cz = np.array([-z[1] * z[0] / nz, 1.0, -z[1] * z[2] / nz])
    jr, jrd = np.zeros((3, nv)), np.zeros((3, nv))
    mujoco.mj_jacBody(m, d, None, jr, t)
    mujoco.mj_jacDot(m, d, None, jrd, d.xpos[t], t)
    Jp = np.zeros((1, n))
    Jp[0, :nq] = (cz @ jr)[qd]
    tasks.append((w["pitch"], Jp, [targets.pitch_acc - cz @ jrd @ d.qvel]))
    Jb = np.zeros((2, n))
    Jb[:, 3:6] = d.xmat[1].reshape(3, 3)[[0, 2]]
    tasks.append((w["pelvis"], Jb, targets.pelvis_acc[[0, 2]]))
    Jq = np.zeros((nq - nb, n))
    Jq[:, nb:nq] = np.eye(nq - nb)
    tasks.append((w["posture"], Jq, targets.joint_acc[qd[nb:] - nb]))
    tasks.append((w["reg_qdd"], np.eye(n)[:nq], np.zeros(nq)))
    tasks.append((w["reg_force"], np.eye(n)[nq:], np.zeros(n - nq)))
    P = sum(wt * J.T @ J for wt, J, _ in tasks)
    q = -sum(wt * J.T @ np.asarray(b) for wt, J, b in tasks)
    return P, q, np.vstack(rows), np.array(lo), np.array(hi), np.array(corners)


def unpack(qp):
    """The dense P (symmetric) and A of the compiled data's CSC entries."""
    P = np.zeros((qp.n, qp.n))
    P[qp.P_idx[0], qp.P_idx[1]] = qp.Px
    P = np.triu(P) + np.triu(P, 1).T
    A = np.zeros((qp.nrows, qp.n))
    A[qp.A_idx[0], qp.A_idx[1]] = qp.Ax
    return P, A


@pytest.mark.parametrize("arms_outside", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_compiled_qp_data_equals_the_dense_equations(robot, arms_outside, seed):
    qp = ContactQP(robot, friction=FRICTION, arms_outside=arms_outside)
    d, rng = state_data(robot, seed)
    targets = Targets(rng.normal(0, 1, 3), float(rng.normal()), rng.normal(0, 1, 3),
                      rng.normal(0, 5, robot.nu))
    qp.assemble(d, targets)
    P, q, A, lo, hi, corners = dense(qp, d, targets)
    Pc, Ac = unpack(qp)
    # entries of ~1e2 (M, Jacobians, 1/m^2 weights) computed in another order: round-off
    np.testing.assert_allclose(Ac, A, rtol=0, atol=1e-10)
    np.testing.assert_allclose(Pc, P, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(qp.q, q, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(qp.l, lo, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(qp.u, hi, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(qp.corners, corners, rtol=0, atol=1e-14)
    # no entry of A outside its declared sparsity pattern
    outside = np.ones_like(A, dtype=bool)
    outside[qp.A_idx[0], qp.A_idx[1]] = False
    assert np.all(A[outside] == 0.0)


def test_the_data_follow_the_mjdata_they_are_given(robot):
    """A second MjData rebinds: the data are of the state given, not the first one."""
    qp = ContactQP(robot, friction=FRICTION)
    targets = Targets(np.zeros(3), 0.0, np.zeros(3), np.zeros(robot.nu))
    d0, _ = state_data(robot, 0)
    d1, _ = state_data(robot, 1)
    qp.assemble(d0, targets)
    l0 = qp.l.copy()
    qp.assemble(d1, targets)
    lo = dense(qp, d1, targets)[3]
    np.testing.assert_allclose(qp.l, lo, rtol=1e-12, atol=1e-9)
    assert not math.isclose(float(np.abs(l0 - qp.l).max()), 0.0)
