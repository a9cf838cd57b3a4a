"""A builder: the data of the whole-body QP (:mod:`controllers.wholebody_qp`) as one
compiled CasADi Function, so that a sample assembles its QP in one call.

Inputs, each bound once to the array that holds it (:class:`lab.core.jit.Buffered`):
MuJoCo's ``qvel``, ``qfrc_bias``, ``qfrc_passive``, ``xpos`` and ``xmat`` where MuJoCo
keeps them, and the QP's own ``M`` (``mj_fullM``), the feet's ``[Jp; Jr]`` and
``[Jp'; Jr']`` (``mj_jacBody``/``mj_jacDot`` at each foot's origin ``o``), the torso's
``Jr`` and ``Jr'`` and the targets ``[cm_acc; pitch_acc; pelvis_acc; joint_acc]``.
Outputs, written where the solver reads them: ``Ax``, ``Px`` (upper triangle), ``q``,
``l``, ``u``, the corners' point Jacobians, the corners and ``h``.  A corner
``p = o + R c`` of a foot moves with ``p' = o' + omega x (p - o)``, so its Jacobian is
the foot's ``Jp - [R c]_x Jr``.  Every expression is the one the module docstring of
:mod:`controllers.wholebody_qp` writes; this module only evaluates them in C.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from lab.core.jit import compile_function

INPUTS = ("M", "JF", "JD", "qvel", "qfrc_bias", "qfrc_passive", "xpos", "xmat", "jr", "jrd",
          "targets")
OUTPUTS = ("Ax", "Px", "q", "l", "u", "Jc", "corners", "h")


def pitch_row(z) -> tuple:
    """``c`` with ``phi' = c . omega`` for the pitch ``phi = atan2(z_x, z_z)`` of a body
    whose z axis is ``z`` and whose angular velocity is ``omega`` (world):
    ``c = (-z_y z_x / n, 1, -z_y z_z / n)``, ``n = z_x^2 + z_z^2`` (numbers or CasADi
    expressions alike)."""
    n = z[0] * z[0] + z[2] * z[2]
    return (-z[1] * z[0] / n, 1.0, -z[1] * z[2] / n)


def _rows(flat, nrow: int, ncol: int):
    """The (nrow, ncol) matrix whose row-major entries are ``flat``."""
    return ca.reshape(flat, ncol, nrow).T


def _flat(mat):
    """A matrix's entries, row-major, as a column."""
    return ca.reshape(mat.T, -1, 1)


def _skew(r):
    return ca.vertcat(ca.horzcat(0, -r[2], r[1]), ca.horzcat(r[2], 0, -r[0]),
                      ca.horzcat(-r[1], r[0], 0))


def qp_data_function(qp, nbody: int) -> ca.Function:
    """The compiled ``qp_data`` Function of ``qp`` (a ``ContactQP`` whose structure,
    ``A``'s source map ``_src``/``_sign``/``_const``, ``P``'s constant part and moving
    places, is set) for a model of ``nbody`` bodies."""
    SX = ca.SX
    nv, nb, nu, nc, nq = qp.nv, qp.nb, qp.nu, qp.nc, qp.nqdd
    nfeet = len(qp.feet)
    M_in = SX.sym("M", nv * nv)
    JF_in, JD_in = SX.sym("JF", nfeet * 6 * nv), SX.sym("JD", nfeet * 6 * nv)
    v, bias, passive = SX.sym("qvel", nv), SX.sym("qfrc_bias", nv), SX.sym("qfrc_passive", nv)
    xpos, xmat = SX.sym("xpos", 3 * nbody), SX.sym("xmat", 9 * nbody)
    jr_in, jrd_in, tg = SX.sym("jr", 3 * nv), SX.sym("jrd", 3 * nv), SX.sym("targets", 7 + nu)
    cm_acc, pitch_acc, pelvis_acc, joint_acc = tg[0:3], tg[3], tg[4:7], tg[7:]
    M = _rows(M_in, nv, nv)
    R_of = lambda b: _rows(xmat[9 * b : 9 * b + 9], 3, 3)  # noqa: E731
    w, qd, pd = qp.w, qp.qdofs, qp.pdofs

    h = bias - passive
    hq = h[qd.tolist()]
    if len(pd):  # the prescribed joints' accelerations, and what they ask of the rest
        hq = hq + M[qd.tolist(), pd.tolist()] @ joint_acc[(pd - nb).tolist()]

    # the corners and their point Jacobians, from their foot's
    foot_of = {b: k for k, b in enumerate(qp.feet)}
    corners, jacs = [], []
    for c in range(nc):
        b = int(qp.corner_body[c])
        k = foot_of[b]
        JF = _rows(JF_in[k * 6 * nv : (k + 1) * 6 * nv], 6, nv)
        r = R_of(b) @ ca.DM(qp.corners_local[c])
        corners.append(xpos[3 * b : 3 * b + 3] + r)
        jacs.append(_flat(JF[:3, :] - _skew(r) @ JF[3:, :]))
    Jc = ca.vertcat(*jacs)

    # A: every entry from one place of [M; Jc; JF; constants] (ContactQP.__init__)
    buf = ca.vertcat(M_in, Jc, JF_in, ca.DM(qp._const))
    Ax = ca.vertcat(*[s * buf[int(i)] for i, s in zip(qp._src, qp._sign, strict=True)])

    # l, u: base rows, joint rows (torque limits), still feet, friction (constant)
    rhs = []
    for k in range(nfeet):
        JF = _rows(JF_in[k * 6 * nv : (k + 1) * 6 * nv], 6, nv)
        JD = _rows(JD_in[k * 6 * nv : (k + 1) * 6 * nv], 6, nv)
        rhs.append(-((JD + qp.k_foot * JF) @ v))
    tmax = ca.DM(qp.tau_max[qp.joint_of_col])
    fric_l, fric_u = ca.DM(qp.l[qp.r_fric :]), ca.DM(qp.u[qp.r_fric :])
    lo = ca.vertcat(-hq[:nb], -tmax - hq[nb:], *rhs, fric_l)
    hi = ca.vertcat(-hq[:nb], tmax - hq[nb:], *rhs, fric_u)

    # the cost: the pitch task (torso columns), the pelvis (base rotation), posture, CM
    Px = SX(ca.DM(qp.Px_const))
    q = SX.zeros(qp.n)
    t = qp.torso
    z = R_of(t)[:, 2]
    cz = ca.vertcat(*pitch_row(z))
    jr, jrd = _rows(jr_in, 3, nv), _rows(jrd_in, 3, nv)
    j = (cz.T @ jr[:, qp.torso_dofs.tolist()]).T
    outer = j @ j.T
    nt = len(qp.torso_dofs)
    for at, to in zip(qp._pitch_at, qp._pitch_to, strict=True):
        Px[int(to)] += w["pitch"] * outer[int(at) // nt, int(at) % nt]
    tc = qp.torso_cols.tolist()
    q[tc] += w["pitch"] * j * (cz.T @ (jrd @ v) - pitch_acc)
    Rb = R_of(1)[[0, 2], :]  # world roll and yaw rows of the base
    pel = w["pelvis"] * Rb.T @ Rb
    for at, to in zip(qp._pelvis_at, qp._pelvis_to, strict=True):
        Px[int(to)] += pel[int(at) // 3, int(at) % 3]
    q[3:6] -= w["pelvis"] * Rb.T @ pelvis_acc[[0, 2]]
    q[qp.joint_cols.tolist()] -= w["posture"] * joint_acc[qp.joint_of_col.tolist()]
    q[nq:] -= w["cm"] * ca.DM(qp.G.T) @ (cm_acc + ca.DM([0.0, 0.0, qp.g]))

    outs = [Ax, Px, q, lo, hi, Jc, ca.vertcat(*corners), h]
    ins = [M_in, JF_in, JD_in, v, bias, passive, xpos, xmat, jr_in, jrd_in, tg]
    return compile_function("qp_data", ins, [ca.densify(o) for o in outs], list(INPUTS),
                            list(OUTPUTS))


def post_function(qp) -> ca.Function:
    """The compiled ``qp_post(y, M, h, Jc, targets) -> [qdd, tau, f]`` of ``qp``: the
    solution's accelerations (the prescribed joints' from ``targets``) with the base's
    six recomputed from its rows, ``M_bb qdd_b = (Jc^T f - h)_b - M_ba qdd_a``, so that
    ``(qdd, tau, f)`` satisfy all ``nv`` equations of motion to round-off whatever the
    solver's tolerance; the joints' torques ``tau = (M qdd + h - Jc^T f)_a``."""
    SX = ca.SX
    nv, nb, nu, nc, nq = qp.nv, qp.nb, qp.nu, qp.nc, qp.nqdd
    y, M_in, h = SX.sym("y", qp.n), SX.sym("M", nv * nv), SX.sym("h", nv)
    Jc_in, tg = SX.sym("Jc", nc * 3 * nv), SX.sym("targets", 7 + nu)
    M, Jc = _rows(M_in, nv, nv), _rows(Jc_in, 3 * nc, nv)
    acc = [None] * nv
    for i, dof in enumerate(qp.qdofs):
        acc[dof] = y[i]
    for dof in qp.pdofs:
        acc[dof] = tg[7 + dof - nb]
    qa = ca.vertcat(*acc[nb:])
    f = y[nq:]
    Jf = Jc.T @ f
    qb = ca.solve(M[:nb, :nb], Jf[:nb] - h[:nb] - M[:nb, nb:] @ qa)
    qdd = ca.vertcat(qb, qa)
    tau = M[nb:, :] @ qdd + h[nb:] - Jf[nb:]
    return compile_function("qp_post", [y, M_in, h, Jc_in, tg],
                            [ca.densify(o) for o in (qdd, tau, f)],
                            ["y", "M", "h", "Jc", "targets"], ["qdd", "tau", "f"])


def bind(fn: ca.Function, qp, d):
    """``fn`` evaluated in place on MuJoCo's ``d`` and ``qp``'s arrays."""
    from lab.core.jit import Buffered

    arrays = {"M": qp.M, "JF": qp.JF, "JD": qp.JD, "qvel": d.qvel, "qfrc_bias": d.qfrc_bias,
              "qfrc_passive": d.qfrc_passive, "xpos": d.xpos, "xmat": d.xmat, "jr": qp.jr,
              "jrd": qp.jrd, "targets": qp.targets, "Ax": qp.Ax, "Px": qp.Px, "q": qp.q,
              "l": qp.l, "u": qp.u, "Jc": qp.Jc, "corners": qp.corners, "h": qp.h}
    flat = {k: np.asarray(a).reshape(-1) for k, a in arrays.items()}
    for k, a in arrays.items():
        if not np.shares_memory(flat[k], a):
            raise ValueError(f"{k} must be one contiguous array to be bound in place")
    return Buffered(fn, {i: flat[k] for i, k in enumerate(INPUTS)},
                    res={i: flat[k] for i, k in enumerate(OUTPUTS)})
