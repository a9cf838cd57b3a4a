"""Whole-body control: any template controller of the double pendulum drives a humanoid
(Section V's model tracking, generalised as in the force-control work that followed).

Each period (1 kHz by default) the controller

1. measures the template state on the robot (:meth:`WholeBody.template_state`): with
   ``c_x`` the robot's CM ahead of the template's ankle and ``phi`` the torso's pitch
   from its rest pitch, the fitted pendulum's ``q = (q0, q1)`` is the one with that CM
   and that upper-link angle ``phi = q0 + q1``::

       m c_x = K1 sin q0 + K2 sin phi,   K1 = L1 (m1 c1 + m2),   K2 = m2 c2 L2
       q0' = (m c_x' - K2 cos(phi) phi') / (K1 cos q0),   q1' = phi' - q0'

2. runs the template controller on it (a sampled one at its own period, the torque
   held between samples; a continuous one compiled once, its state ``z`` advanced by
   linearly implicit Euler steps of at most :data:`SUB_STEP_S`), and the template's
   forward dynamics (Eq. 1) at that
   torque give the desired CM acceleration ``x_cm'' = J_x a + Jdot_x v`` and the
   desired torso pitch acceleration ``a0 + a1`` (the ankle and the hip strategy);
3. solves the QP of :mod:`controllers.wholebody_qp` (floating-base equations of
   motion, feet that do not accelerate, friction pyramids and unilateral corner forces,
   torque limits), which also holds the CM's height and lateral place, the pelvis's
   roll and yaw and the joints' rest posture with PD accelerations; and sends its
   joint torques.

``info``: ``solve_us`` (the whole call, measured with ``time.perf_counter``),
``qp_status`` (0 solved; else the solver's code, and the last good torque is held),
``qp_iter``, ``tmpl_tau0_Nm``, ``tmpl_tau1_Nm``, ``cm_xdd_des_mps2``, ``pitch_dd_des_radps2``.
"""

from __future__ import annotations

import math
import time

import numpy as np

from controllers.base import Command, SampledController
from controllers.registry import register
from controllers.wholebody_data import pitch_row
from controllers.wholebody_qp import QP_SOLVERS, ContactQP
from lab.core.jit import Buffered, compile_function

SUB_STEP_S = 5e-4  # [s] step of a continuous template's state (linearly implicit Euler)
TORSO = "torso_2_link"  # the body whose pitch stands for the template's upper link
PD_GAINS = {  # (stiffness [1/s^2], damping [1/s]) of the tasks the template leaves free
    "cm_yz": (100.0, 20.0),
    "pelvis": (100.0, 20.0),
    "posture": (50.0, 14.0),
}


def compile_template(template_model, ctrl, period_s: float):
    """A builder: the template controller's law and the template's forward dynamics as
    one CasADi Function ``step(x, z) -> [tau; z_next; cm_xdd; pitch_dd]`` (continuous
    controllers: ``z`` advanced over one period, ``x`` held, by linearly implicit Euler
    steps of at most :data:`SUB_STEP_S` (copr's ``K_tau = 1e4 1/s`` is stiff); ``tau`` is
    the law's torque at ``z_next``), or
    ``acc(x, tau) -> [cm_xdd; pitch_dd]`` (sampled ones)."""
    import casadi as ca

    n = template_model.nq
    fn = template_model.fn

    def accelerations(x, tau):
        q, v = x[:n], x[n:]
        a = fn.forward_dynamics(q, v, tau, ca.DM.zeros(n))
        _, _, Jx, _, dJx_v, _ = fn.com(q, v)
        return ca.mtimes(Jx, a) + dJx_v, a[0] + a[1]

    for sym in (ca.SX, ca.MX):  # SX where the law allows it (faster), else MX
        try:
            x = sym.sym("x", 2 * n)
            if ctrl.kind == "continuous":
                z = sym.sym("z", ctrl.nz)
                zdot = ctrl.law(x, z).zdot
                rate = ca.Function("rate", [x, z], [zdot, ca.jacobian(zdot, z)])
                n_sub = max(1, math.ceil(period_s / SUB_STEP_S - 1e-9))
                dt, zk = period_s / n_sub, z
                for _ in range(n_sub):  # linearly implicit Euler: stiff K_tau stays stable
                    f, J = rate(x, zk)
                    zk = zk + ca.solve(ca.DM.eye(ctrl.nz) - dt * J, dt * f)
                tau = ctrl.law(x, zk).tau
                xdd, pdd = accelerations(x, tau)
                out = ca.vertcat(tau, zk, xdd, pdd)  # one output: one conversion a call
                return compile_function("template_step", [x, z], [out], ["x", "z"],
                                        ["tau_z_next_cm_xdd_pitch_dd"])
            tau = sym.sym("tau", n)
            out = ca.vertcat(*accelerations(x, tau))
            return compile_function("template_acc", [x, tau], [out], ["x", "tau"],
                                    ["cm_xdd_pitch_dd"])
        except (RuntimeError, NotImplementedError, TypeError):
            if sym is ca.MX:
                raise
    raise AssertionError("unreachable")


def compile_measure(m, torso: int, K1: float, K2: float, mass: float):
    """A builder: the template state and the tasks' PD targets on the robot as one
    compiled Function ``measure(qpos, qvel, xmat, subtree_com, jcom, jr, params) ->
    [xt, targets, cm, cm_vel, pitch]`` of MuJoCo's arrays (``jcom`` the Jacobian of the
    robot's CM, ``jr`` the torso's rotational one); ``params = [ankle_x, pitch0,
    cm_ref (3), q_rest (nu)]``.  ``xt`` is the module docstring's map; ``targets`` the
    QP's ``[cm_acc; pitch_acc; pelvis_acc; joint_acc]`` with the template's two (the CM's
    x and the pitch) left at 0 for the template to write; ``pitch`` the torso's
    ``atan2(z_x, z_z)``, not less ``pitch0``."""
    import casadi as ca

    SX = ca.SX
    nq, nv, nu = m.nq, m.nv, m.nu
    qpos, qvel = SX.sym("qpos", nq), SX.sym("qvel", nv)
    xmat, scom = SX.sym("xmat", 9 * m.nbody), SX.sym("subtree_com", 3 * m.nbody)
    jcom, jr, par = SX.sym("jcom", 3 * nv), SX.sym("jr", 3 * nv), SX.sym("params", 5 + nu)
    ankle_x, pitch0, cm_ref, q_rest = par[0], par[1], par[2:5], par[5:]
    c = scom[3:6]  # the subtree of body 1, the base: the whole robot
    dc = ca.reshape(jcom, nv, 3).T @ qvel
    z = ca.reshape(xmat[9 * torso : 9 * torso + 9], 3, 3).T[:, 2]
    pitch = ca.atan2(z[0], z[2])
    phi = pitch - pitch0
    dphi = ca.vertcat(*pitch_row(z)).T @ (ca.reshape(jr, nv, 3).T @ qvel)
    s0 = (mass * (c[0] - ankle_x) - K2 * ca.sin(phi)) / K1
    q0 = ca.asin(ca.fmin(ca.fmax(s0, -1.0), 1.0))
    v0 = (mass * dc[0] - K2 * ca.cos(phi) * dphi) / (K1 * ca.cos(q0))
    xt = ca.vertcat(q0, phi - q0, v0, dphi - v0)
    kp, kd = PD_GAINS["cm_yz"]
    cm_acc = -kp * (c - cm_ref) - kd * dc
    R = ca.reshape(xmat[9:18], 3, 3).T  # the base's
    kp, kd = PD_GAINS["pelvis"]
    # small-angle roll and yaw of the pelvis (world): from R's off-diagonal terms
    err = 0.5 * ca.vertcat(R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1])
    pelvis_acc = -kp * err - kd * (R @ qvel[3:6])
    kp, kd = PD_GAINS["posture"]
    joint_acc = kp * (q_rest - qpos[nq - nu :]) - kd * qvel[nv - nu :]
    targets = ca.vertcat(0.0, cm_acc[1:], 0.0, pelvis_acc, joint_acc)
    names = ["qpos", "qvel", "xmat", "subtree_com", "jcom", "jr", "params"]
    return compile_function(
        "wholebody_measure", [qpos, qvel, xmat, scom, jcom, jr, par],
        [ca.densify(o) for o in (xt, targets, c, dc, pitch)], names,
        ["xt", "targets", "cm", "cm_vel", "pitch"])


def _template_defaults(name: str, robot) -> dict:
    """Parameters a registry controller gets on this robot unless given: its foot (the
    soles' heel and toe about the template's ankle) and its hip-torque limit."""
    import controllers

    allowed = controllers.parameters(name)
    out = {}
    if "foot_m" in allowed:
        out["foot_m"] = tuple(float(f) for f in robot.template_foot_m)
    if "torque_limit_Nm" in allowed:
        out["torque_limit_Nm"] = float(robot.numbers["hip_torque_limit_Nm"])
    return out


class WholeBody(SampledController):
    """A template controller of the fitted double pendulum driving ``robot`` (a
    :class:`lab.core.humanoid.Humanoid`) through one QP per period.

    ``template``: a registry name (built by ``controllers.make`` on the fitted template
    with ``template_params``, the robot's foot and hip limit by default) or a built
    controller, which must control a two-link model.  ``foot_margin_m`` moves the
    template's foot edges inwards; ``qp_solver`` is one of :data:`QP_SOLVERS`;
    ``friction``, ``sole_inset_m``, ``qp_eps``, ``qp_max_iter``, ``arms_outside_qp`` and
    ``weights`` go to :class:`controllers.wholebody_qp.ContactQP`.  After each call
    ``last_solution`` holds the QP's :class:`controllers.wholebody_qp.Solution`.
    """

    kind = "sampled"

    def __init__(self, robot, template="copr", template_params=None, qp_solver="osqp",
                 period_s=1e-3, foot_margin_m=0.002, friction=0.7, sole_inset_m=0.0,
                 qp_eps=1e-4, qp_max_iter=4000, arms_outside_qp=False, weights=None):
        import controllers
        from lab.core.humanoid import fit_template
        from lab.core.models import build_model
        from lab.core.params import check_positive, check_range

        if not hasattr(robot, "mj"):
            raise ValueError(f"robot = {robot!r} is not allowed: it must be a MuJoCo humanoid "
                             "(lab.core.humanoid.talos())")
        if qp_solver not in QP_SOLVERS:
            raise ValueError(f"qp_solver = {qp_solver!r} is not allowed: choose one of "
                             f"{', '.join(QP_SOLVERS)}")
        self.period_s = check_range("period_s", period_s, 1e-4, 0.02)
        check_positive("qp_eps", qp_eps)
        check_range("qp_max_iter", qp_max_iter, 1, 10**6)
        check_range("friction", friction, 0.05, 2.0)
        self.model = robot
        self.robot = robot
        self.template_model = build_model(fit_template(robot))
        if isinstance(template, str):
            known = template in controllers.available()
            params = _template_defaults(template, robot) if known else {}
            if "foot_m" in params:
                lo, hi = params["foot_m"]
                check_range("foot_margin_m", foot_margin_m, 0.0, 0.5 * min(-lo, hi))
                params["foot_m"] = (lo + foot_margin_m, hi - foot_margin_m)
            params.update(template_params or {})
            ctrl = controllers.make(template, self.template_model, **params)
        else:
            if template_params:
                raise ValueError("template_params is not allowed with a built template "
                                 "controller: give its parameters when building it")
            ctrl = template
        tm = getattr(ctrl, "model", None)
        if getattr(tm, "nq", None) != 2 or getattr(tm, "nu", None) != 2 or \
                getattr(ctrl, "kind", None) not in ("continuous", "sampled"):
            raise ValueError(
                f"template = {getattr(ctrl, 'name', template)!r} is not allowed: it controls "
                f"{getattr(tm, 'name', tm)!r} with nq = {getattr(tm, 'nq', None)}, and a "
                "whole-body template must control a double pendulum (nq = nu = 2)")
        if ctrl.kind == "sampled":
            check_range("template period_s", ctrl.period_s, self.period_s, 10.0)
        self.template = ctrl
        self.template_fn = compile_template(tm, ctrl, self.period_s)
        self._template_call = Buffered(self.template_fn)  # evaluated in place
        self.qp = ContactQP(robot, solver=qp_solver, friction=friction,
                            sole_inset_m=sole_inset_m, weights=weights, eps=qp_eps,
                            max_iter=qp_max_iter, arms_outside=arms_outside_qp)
        p = tm.params
        l1, l2 = p.links
        self._K1 = l1.length_m * (l1.mass_kg * l1.com_frac + l2.mass_kg)
        self._K2 = l2.mass_kg * l2.com_frac * l2.length_m
        self._mass = p.total_mass_kg
        import mujoco

        self._mujoco = mujoco
        m = robot.mj
        self.data = d = mujoco.MjData(m)
        self._torso = m.body(TORSO).id
        self._jcom, self._jr = np.zeros((3, robot.nv)), np.zeros((3, robot.nv))
        self._params = np.zeros(5 + robot.nu)  # [ankle_x, pitch0, cm_ref, q_rest]
        self._params[5:] = robot.rest_state[robot.nq - robot.nu : robot.nq]
        self._xt, self._c, self._dc, self._phi = np.zeros(4), np.zeros(3), np.zeros(3), np.zeros(1)
        flat = lambda a: a.reshape(-1)  # noqa: E731 - views of MuJoCo's own arrays
        self._measure = Buffered(
            compile_measure(m, self._torso, self._K1, self._K2, self._mass),
            {0: d.qpos, 1: d.qvel, 2: flat(d.xmat), 3: flat(d.subtree_com),
             4: flat(self._jcom), 5: flat(self._jr), 6: self._params},
            res={0: self._xt, 1: self.qp.targets, 2: self._c, 3: self._dc, 4: self._phi})
        self._nb = robot.nv - robot.nu
        self.reset(robot.rest_state)

    def default_trial(self):
        """The robot standing at rest, on its own MuJoCo step (TIMESTEP_S: its light
        joints need it), for 2 s (a generic trial; the studies choose their own)."""
        from lab.core.humanoid import TIMESTEP_S

        return {"x0": self.robot.rest_state.copy(), "dt": TIMESTEP_S, "t_final": 2.0}

    # --- the template state ---------------------------------------------------------
    def _kinematics(self, x) -> None:
        """MuJoCo's terms at robot state ``x`` and the compiled measure on them."""
        mj, m, d = self._mujoco, self.robot.mj, self.data
        d.qpos[:] = x[: m.nq]
        d.qvel[:] = x[m.nq : m.nq + m.nv]
        mj.mj_kinematics(m, d)
        mj.mj_comPos(m, d)
        mj.mj_crb(m, d)
        mj.mj_comVel(m, d)
        mj.mj_passive(m, d)
        mj.mj_rne(m, d, 0, d.qfrc_bias)
        mj.mj_jacSubtreeCom(m, d, self._jcom, 1)
        mj.mj_jacBody(m, d, None, self._jr, self._torso)
        self._measure()

    def template_state(self, x) -> np.ndarray:
        """The template's ``[q0, q1, v0, v1]`` measured on robot state ``x`` (see the
        module docstring for the map)."""
        self._kinematics(self._state(x))
        return self._xt.copy()

    def _state(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.shape != (self.robot.nx,) or not np.all(np.isfinite(x)):
            raise ValueError(f"x of shape {x.shape} is not allowed: it must be {self.robot.nx} "
                             "finite numbers, [qpos; qvel] of the robot")
        return x

    # --- the protocol ---------------------------------------------------------------
    def reset(self, x0) -> None:
        """The template's ankle from the soles at ``x0`` (where the rest CM's ground
        point sits relative to them), the CM's height and lateral place held from
        ``x0``, the template controller reset on the template state at ``x0``."""
        x0 = self._state(x0)
        d, par = self.data, self._params
        self._kinematics(self.robot.rest_state)
        feet_rest = np.mean([d.xpos[b] for b in self.qp.feet], axis=0)
        pitch0, cm_rest = float(self._phi[0]), self._c.copy()
        self._kinematics(x0)
        feet = np.mean([d.xpos[b] for b in self.qp.feet], axis=0)
        par[0] = feet[0] + cm_rest[0] - feet_rest[0]  # the template's ankle
        par[1] = pitch0
        par[2:5] = self._c  # the CM's height and lateral place, held
        self._measure()
        xt = self._xt.copy()
        self._u_safe = None
        self.qp.reset()
        self._reset_template(xt)
        self.control(0.0, x0)  # the solver's warm start, and a torque to hold on failure
        self._reset_template(xt)

    def _reset_template(self, xt) -> None:
        ctrl = self.template
        self._next_sample = 0.0
        self._tmpl_tau = np.zeros(2)
        if ctrl.kind == "continuous":
            self._z = np.asarray(ctrl.initial_state(xt), float).ravel()
        else:
            ctrl.reset(xt)
            self._z = np.zeros(0)

    def _template_targets(self, t: float, xt: np.ndarray) -> tuple[float, float]:
        ctrl, call = self.template, self._template_call
        x_in, second, out = call.args[0], call.args[1], call.res[0]
        x_in[:] = xt
        if ctrl.kind == "continuous":
            nz = len(self._z)
            second[:] = self._z
            call()
            self._tmpl_tau, self._z = out[:2].copy(), out[2 : 2 + nz].copy()
            return float(out[2 + nz]), float(out[3 + nz])
        if t >= self._next_sample - 1e-12:
            self._tmpl_tau = np.asarray(ctrl.control(t, xt.copy()).u, float).ravel()
            self._next_sample = t + ctrl.period_s
        second[:] = self._tmpl_tau
        call()
        return float(out[0]), float(out[1])

    def control(self, t, x) -> Command:
        start = time.perf_counter()
        self._kinematics(self._state(x))  # the template state and the PD targets
        xdd, pdd = self._template_targets(float(t), self._xt)
        tg, nb = self.qp.targets, self._nb
        tg[0], tg[3] = xdd, pdd
        sol = self.qp.solve(self.data)
        if sol.status == 0:
            u = np.minimum(np.maximum(sol.tau, -self.qp.tau_max), self.qp.tau_max)
            self._u_safe = u
        elif self._u_safe is not None:
            u = self._u_safe.copy()
        else:  # nothing solved yet: the bias torques, clipped
            u = np.clip(self.qp.h[nb:], -self.qp.tau_max, self.qp.tau_max)
        info = {
            "qp_status": float(sol.status),
            "qp_iter": float(sol.iterations),
            "tmpl_tau0_Nm": float(self._tmpl_tau[0]),
            "tmpl_tau1_Nm": float(self._tmpl_tau[1]),
            "cm_xdd_des_mps2": xdd,
            "pitch_dd_des_radps2": pdd,
        }
        self.last_solution = sol
        info["solve_us"] = (time.perf_counter() - start) * 1e6
        return Command(u=u, info=info)


# In the registry as "wholebody", meant for the robot "talos" (lab.core.models.ROBOTS).
register("wholebody", default_model="talos")(WholeBody)
