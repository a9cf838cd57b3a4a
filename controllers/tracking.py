"""Model tracking control (Section IV, Eqs. 11-15): a robot with more links follows a
double inverted pendulum that the CoP regulator balances.

The controller simulates the *model* (a double pendulum fitted to the robot) forward
inside itself, with :class:`controllers.copr.CoPRegulator` balancing it, and drives
the robot's operating points onto the model's:

* operating points ``P = (x_hip, z_hip, x_head, z_head)``: the robot's hip (top of
  link ``n-2``) and head (top of its last link) against the model's middle joint and
  tip (Fig. 11);
* Eq. (15): ``tau_r = N_r + M_r Jbar_r (Jdot_m dtheta_m + J_m M_m^-1 (tau_m - N_m)
  - Jdot_r dtheta_r + K_p e + K_d de)``, ``e = P_m - P_r``, so that
  ``e'' + K_d e' + K_p e = 0`` (Eq. 12) wherever ``J_r Jbar_r`` is the identity;
* Eq. (14): the model's desired CM is ``-K_i`` times the integral of the robot's CM
  (x, relative to the ankle), so the robot's CM ends over the ankle.

Internal state ``z`` (Section IV's "full state" less the robot's own):
``[theta_m (2), dtheta_m (2), tau_m (2), int CM_robot dt (1) [m s], clock (1) [s]]``.
The clock only serves pushes that also reach the model.

The generalized inverse (:func:`generalized_inverse`).  ``J_r`` is 4 x 3, so
``Lambda^-1 = J_r M_r^-1 J_r^T`` (4 x 4) has rank 3 and the textbook dynamically
consistent inverse ``M^-1 J^T (J M^-1 J^T)^-1`` does not exist.  We regularize by
the Moore-Penrose pseudo-inverse of ``Lambda^-1`` (the limit ``lambda -> 0`` of the
damped ``(Lambda^-1 + lambda I)^-1``).  For a ``J`` of full column rank this is
exactly ``(J^T J)^-1 J^T``: the joint accelerations that meet the four desired
operating-point accelerations in the least-squares sense, metres weighted alike, and
``J Jbar`` is the orthogonal projector onto range(J) (``J Jbar J = J``).  The one lost
direction is the torso's length, which robot and model share (``L2m = L3r``), so the
model's operating points are always reachable and, to second order in the error,
nothing is lost.  ``inverse_damping > 0`` selects the damped form instead.

Choices the paper leaves open are parameters:

``model_inertia``
    ``"fitted"`` (default): the model's second link carries the torso's inertia (the
    robot's top link, Table III), its first link the tibia and femur lumped at the
    starting posture (their joint centre of mass projected onto the ankle-hip line,
    their inertia about it by the parallel-axis theorem).  ``"torso"``: the torso's
    inertia on link 2 and a uniform rod for link 1.  ``"rod"``: uniform rods; the
    model torso then has 1/9 of the robot's and the tracking is meaningless (the
    README has the numbers).
``model_disturbance``
    ``None`` (default: the push reaches the robot only), or the lab.Impulse / lab.Push
    (or a list; or mappings with the study files' keys, see ``_as_disturbance``) that
    the simulator applies to the robot, which then also acts on the model at the same
    fraction of its top link (the torso, which both share).  The model integrates its
    push; Eq. (13)'s feed-forward is the model's acceleration *without* it (as
    printed), since the robot receives its own push physically: feeding the model's
    push forward as well would apply it to the robot twice.  An
    impulse must act at t = 0 (it is folded into the model's initial velocity; a
    continuous law cannot jump its state later).
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from controllers.base import ContinuousController, Law, split_state
from controllers.copr import CoPRegulator
from controllers.registry import register
from lab.core.disturbances import Impulse, Push
from lab.core.models import build_model
from lab.core.params import ChainParams, Link

MODEL_INERTIAS = ("fitted", "torso", "rod")
LEG_FACTOR = 0.95  # Section V: L1m = 0.95 (L1r + L2r), so the robot's knee stays bent
OBSERVE_FOOT_M = (-1.0, 1.0)  # [m] a CoP bound that lets a trial run through an excursion
MAX_COND_J = 1e8  # cond(J_r) beyond which J_r^T J_r keeps no digit (ModelTracking.check_start)


# --- the generalized inverse -----------------------------------------------------
def generalized_inverse(J, M, damping: float = 0.0):
    """Dynamically consistent generalized inverse ``Jbar`` of a tall ``J`` (m x n,
    m >= n, full column rank) in the metric ``M``; CasADi or numpy in, same out.

    ``damping == 0``: ``M^-1 J^T (J M^-1 J^T)^+`` evaluated in its closed form
    ``(J^T J)^-1 J^T`` (see the module docstring for the identity).
    ``damping > 0`` [1/kg]: ``M^-1 J^T (J M^-1 J^T + damping I)^-1``.
    """
    if isinstance(J, np.ndarray) and isinstance(M, np.ndarray):
        if damping > 0:
            Minv_JT = np.linalg.solve(M, J.T)
            return Minv_JT @ np.linalg.inv(J @ Minv_JT + damping * np.eye(J.shape[0]))
        return np.linalg.solve(J.T @ J, J.T)
    if damping > 0:
        Minv_JT = ca.solve(M, J.T)
        return ca.mtimes(Minv_JT, ca.inv(ca.mtimes(J, Minv_JT) + damping * ca.DM.eye(J.shape[0])))
    return ca.solve(ca.mtimes(J.T, J), J.T)


# --- fitting the model to the robot ------------------------------------------------
def fitted_model_params(robot_params: ChainParams, q0=None, model_inertia: str = "fitted"):
    """Section V's fit: ``L1m = 0.95 (L1r + L2r)``, ``L2m = L3r``, ``m1m = m1r + m2r``,
    ``m2m = m3r`` (for an n-link robot: every link but the top one lumped into the
    model's first link).  ``q0`` is the robot posture that ``"fitted"`` lumps the leg
    inertia at (default: :func:`bent_knee_posture`)."""
    if model_inertia not in MODEL_INERTIAS:
        raise ValueError(
            f"model_inertia = {model_inertia!r} is not allowed: choose one of {MODEL_INERTIAS}"
        )
    links = robot_params.links
    if len(links) < 3:
        raise ValueError(
            f"the robot has {len(links)} links; model tracking needs at least 3 (legs + torso)"
        )
    legs, torso = links[:-1], links[-1]
    L1 = LEG_FACTOR * sum(link.length_m for link in legs)
    m1 = sum(link.mass_kg for link in legs)
    c1, I1 = 0.5, None
    if model_inertia == "fitted":
        q0 = bent_knee_posture(robot_params)[: len(links)] if q0 is None else np.asarray(q0)
        c1, I1 = _lumped_leg(robot_params, q0, L1)
    I2 = None if model_inertia == "rod" else torso.inertia
    return ChainParams(
        links=(
            Link(m1, L1, c1, I1, name="legs"),
            Link(torso.mass_kg, torso.length_m, torso.com_frac, I2, name="torso"),
        ),
        g_mps2=robot_params.g_mps2,
        name=f"tracking_model_{model_inertia}",
        meta={"fitted_to": robot_params.name, "model_inertia": model_inertia},
    )


def _lumped_leg(params: ChainParams, q0, L1m: float) -> tuple[float, float]:
    """(com_frac, inertia about the com) of the robot's leg links lumped at ``q0``,
    seen along the ankle-hip line."""
    angle, base, coms, masses, inertias = 0.0, np.zeros(2), [], [], []
    for link, qi in zip(params.links[:-1], q0):
        angle += qi
        axis = np.array([math.sin(angle), math.cos(angle)])
        coms.append(base + link.com_frac * link.length_m * axis)
        masses.append(link.mass_kg)
        inertias.append(link.inertia)
        base = base + link.length_m * axis
    m = sum(masses)
    c = sum(mi * ci for mi, ci in zip(masses, coms)) / m
    inertia = sum(I + mi * float((ci - c) @ (ci - c)) for I, mi, ci in zip(inertias, masses, coms))
    along = float(c @ base) / float(np.linalg.norm(base))
    return min(max(along / L1m, 0.0), 1.0), inertia


def bent_knee_posture(robot_params: ChainParams, hip_x_m: float = 0.0, torso_rad: float = 0.0):
    """The robot's starting state ``x0 = [q; 0]``: the knee bent forward just enough
    that the ankle-hip distance equals the model's ``L1m = 0.95 (L1r + L2r)`` (so the
    fit is exact), the hip at ``hip_x_m`` ahead of the ankle, the torso at absolute
    angle ``torso_rad`` from vertical.  Three-link robots only."""
    links = robot_params.links
    if len(links) != 3:
        raise ValueError(f"bent_knee_posture needs a 3-link robot, got {len(links)} links")
    L1, L2 = links[0].length_m, links[1].length_m
    d = LEG_FACTOR * (L1 + L2)
    if not abs(hip_x_m) < d:
        raise ValueError(f"hip_x_m = {hip_x_m!r} is not allowed: |hip_x_m| must be < {d:.4f} m")
    cos_knee = (d**2 - L1**2 - L2**2) / (2 * L1 * L2)
    knee = -math.acos(cos_knee)  # femur tilts back from the tibia: the knee points forward
    # direction of the ankle-hip line, and the tibia's angle from it
    line = math.asin(hip_x_m / d)
    tibia_from_line = math.atan2(-L2 * math.sin(knee), L1 + L2 * math.cos(knee))
    q0 = line + tibia_from_line
    q2 = torso_rad - q0 - knee
    return np.array([q0, knee, q2, 0.0, 0.0, 0.0])


def _as_disturbance(d):
    """A lab.Impulse / lab.Push, or the same as a mapping in the study files' keys:
    ``{kind = "impulse", impulse_Ns, at_frac, t_s}`` or ``{kind = "push", force_N,
    duration_s, at_frac, t_s}`` (``link`` may be given and must be -1)."""
    if isinstance(d, (Impulse, Push)) or not hasattr(d, "keys"):
        return d
    d = dict(d)
    kind = d.pop("kind", None)
    common = {"link": d.pop("link", -1), "at": d.pop("at_frac", 0.5), "t": d.pop("t_s", 0.0)}
    try:
        if kind == "impulse":
            out = Impulse(d.pop("impulse_Ns"), **common)
        elif kind == "push":
            out = Push(d.pop("force_N"), d.pop("duration_s"), **common)
        else:
            raise ValueError(
                f"model_disturbance kind = {kind!r} is not allowed: choose 'impulse' or 'push'"
            )
    except KeyError as err:
        raise ValueError(f"model_disturbance of kind {kind!r} needs the key {err}") from None
    if d:
        raise ValueError(f"model_disturbance has unknown key(s) {sorted(d)}")
    return out


def _top_disturbance(d):
    d = _as_disturbance(d)
    if not isinstance(d, (Impulse, Push)):
        raise ValueError(
            f"model_disturbance = {d!r} is not allowed: use lab.Impulse, lab.Push, a list, or None"
        )
    if d.link != -1:
        raise ValueError(
            f"model_disturbance link = {d.link!r} is not allowed: a push reaching the model must "
            "act on the top link (link=-1), the torso that robot and model share"
        )
    if isinstance(d, Impulse) and d.t != 0.0:
        raise ValueError(
            f"model_disturbance Impulse at t = {d.t!r} is not allowed: an impulse reaching the "
            "model must act at t = 0 (use a lab.Push for a later push)"
        )
    return d


@register("tracking", default_model="planar_biped")
class ModelTracking(ContinuousController):
    """Eqs. (11)-(15) with Section V's gains.  ``model`` is the robot (a chain of at
    least 3 links); the tracked double pendulum is fitted to it here."""

    kind = "continuous"

    def __init__(
        self,
        model,
        Kp=(10.0, 10.0, 10.0, 10.0),
        Kd=(10.0, 10.0, 10.0, 10.0),
        Ki: float = 2.5,
        model_inertia: str = "fitted",
        model_disturbance=None,
        inverse_damping: float = 0.0,
        fit_posture=None,
        Q=None,
        R=None,
        k_CMp: float = 400.0,
        k_CMd: float = 50.0,
        k_CoP: float = 100.0,
        K_tau=(1e4, 1e4),
        foot_m=(-0.1, 0.1),
        cm_reading: str = "least_norm",
        cop_star: str = "keep_sign",
    ):
        self.model = model
        self.Kp = self._gains("Kp", Kp)
        self.Kd = self._gains("Kd", Kd)
        if not (math.isfinite(Ki) and Ki >= 0):
            raise ValueError(f"Ki = {Ki!r} is not allowed: it must be a finite gain >= 0")
        if not (math.isfinite(inverse_damping) and inverse_damping >= 0):
            raise ValueError(
                f"inverse_damping = {inverse_damping!r} is not allowed: it must be >= 0 [1/kg]"
            )
        self.Ki = float(Ki)
        self.inverse_damping = float(inverse_damping)
        n = model.nq
        posture = None if fit_posture is None else np.asarray(fit_posture, float)[:n]
        self.tracked = build_model(fitted_model_params(model.params, posture, model_inertia))
        self.model_inertia = model_inertia
        # Eq. (7)'s regulator on the fitted model, its LQR designed on that model.
        self.copr = CoPRegulator(
            self.tracked, Q=Q, R=R, k_CMp=k_CMp, k_CMd=k_CMd, k_CoP=k_CoP, K_tau=K_tau,
            foot_m=foot_m, cm_reading=cm_reading, cop_star=cop_star,
        )  # fmt: skip
        ds = model_disturbance
        if not isinstance(ds, (list, tuple)):
            ds = [ds]
        self.model_disturbances = tuple(_top_disturbance(d) for d in ds if d is not None)
        self.nz = 8

    def default_trial(self) -> dict:
        """What a generic trial of this controller needs beyond the lab's defaults
        (``lab.simulate(model, ctrl, push, **ctrl.default_trial())``): the bent-knee
        start, since upright rest has straight knees where ``J_r`` loses rank (its z
        rows vanish); a rest check that allows the bent knee; and a CoP bound wide
        enough (:data:`OBSERVE_FOOT_M`) to watch the robot's CoP leave the real foot,
        which it does by design (it sits the bent legs' CM offset ahead of the
        model's, whose CoP the regulator holds inside the foot):
        measure that excursion (studies.model_tracking.metrics), do not count it as a
        fall."""
        from lab.core.failure import FailureCriteria

        base = FailureCriteria()
        return {
            "x0": bent_knee_posture(self.model.params),
            "criteria": FailureCriteria(foot_m=OBSERVE_FOOT_M, rest_angle_rad=base.max_joint_rad),
        }

    @staticmethod
    def _gains(name, values):
        try:
            arr = np.asarray(values, dtype=float)
        except (TypeError, ValueError):  # not numbers, or ragged: the message below says
            arr = np.empty(0)
        if arr.ndim == 1 and arr.size == 4:  # (another length: not 4 diagonal gains)
            arr = np.diag(arr)
        if arr.shape != (4, 4) or not np.isfinite(arr).all():
            raise ValueError(f"{name} = {values!r} is not allowed: it needs 4 diagonal gains")
        return arr

    # --- operating points ----------------------------------------------------------
    def robot_points(self, q, v):
        """(P, dP, J, dJ_v) of the robot's hip and head, Eq. (11)'s terms."""
        n = self.model.nq
        hip = getattr(self.model.fn, f"point{n - 2}")(q, v, 1.0)
        head = getattr(self.model.fn, f"point{n - 1}")(q, v, 1.0)
        return tuple(ca.vertcat(a, b) for a, b in zip(hip, head))

    def model_points(self, q, v):
        """(P, dP, J, dJ_v) of the model's middle joint and tip."""
        mid = self.tracked.fn.point0(q, v, 1.0)
        tip = self.tracked.fn.point1(q, v, 1.0)
        return tuple(ca.vertcat(a, b) for a, b in zip(mid, tip))

    # --- the model's share of the push ------------------------------------------------
    def _model_force(self, clock):
        """Horizontal force [N] on each model disturbance at time ``clock``."""
        return [
            ca.if_else(ca.logic_and(clock >= d.t, clock < d.t + d.duration_s), d.force_N, 0.0)
            for d in self.model_disturbances
            if isinstance(d, Push)
        ]

    def _model_pushes(self):
        return [d for d in self.model_disturbances if isinstance(d, Push)]

    # --- the controller interface -------------------------------------------------------
    def fit(self, x0):
        """theta_m = X_m^-1(X_r(theta_r)), dtheta_m = Jbar_m J_r dtheta_r (Section V).

        The inverse is closed-form: the model's first link points at the robot's hip
        and its second along the robot's hip-to-head line.  It is exact when the
        ankle-hip distance is ``L1m`` (as in :func:`bent_knee_posture`); otherwise it
        is the nearest model posture, direction by direction."""
        q, v = split_state(np.asarray(x0, float), self.model.nq)
        P, _, Jr, _ = (np.array(a) for a in self.robot_points(q, v))
        P = P.ravel()
        hip, head = P[:2], P[2:]
        th0 = math.atan2(hip[0], hip[1])
        th1 = math.atan2(head[0] - hip[0], head[1] - hip[1]) - th0
        qm = np.array([th0, th1])
        Jm = np.array(self.model_points(qm, np.zeros(2))[2])
        Jbar_m = generalized_inverse(Jm, self.tracked.mass_matrix(qm))
        vm = Jbar_m @ (Jr @ v)
        return qm, vm

    def check_start(self, x0) -> None:
        """A ``ValueError`` unless Eq. (15) can be evaluated at ``x0``: ``J_r`` (4 x 3)
        must have full column rank, or ``J_r^T J_r`` in :func:`generalized_inverse` is
        singular and the torques are rounding noise (straight knees, upright rest: the
        z rows of ``J_r`` vanish).  Rank is judged by ``cond(J_r) > 1e8``: the inverse
        solves with ``J_r^T J_r``, whose condition number ``cond(J_r)^2`` then exceeds
        ``1 / eps`` (1e16), so no digit of the solution is left."""
        q, v = split_state(np.asarray(x0, float), self.model.nq)
        Jr = np.array(self.robot_points(q, v)[2])
        cond = np.linalg.cond(Jr)
        if not cond < MAX_COND_J:
            raise ValueError(
                f"tracking cannot start from x0 = {np.round(q, 4).tolist()} rad: the robot's "
                f"operating-point Jacobian J_r is singular there (cond(J_r) = {cond:.3g} > "
                f"{MAX_COND_J:g}; straight knees lose the z rows), so Eq. (15) has no "
                "torque; start from ctrl.default_trial(): lab.simulate(model, ctrl, push, "
                "**ctrl.default_trial()) (the bent-knee posture and criteria for it)"
            )

    def initial_state(self, x0):
        self.check_start(x0)
        qm, vm = self.fit(x0)
        for d in self.model_disturbances:
            if isinstance(d, Impulse):
                Jp = self.tracked.point(qm, link=-1, at=d.at)["J"]
                vm = vm + np.linalg.solve(self.tracked.mass_matrix(qm), Jp[0] * d.magnitude_Ns)
        tau_m = self.copr.initial_state(np.concatenate([qm, vm]))
        return np.concatenate([qm, vm, tau_m, [0.0, 0.0]])

    def law(self, x, z) -> Law:
        n = self.model.nq
        q, v = split_state(x, n)
        qm, vm, tau_m, cm_int, clock = z[0:2], z[2:4], z[4:6], z[6], z[7]
        cm_des = -self.Ki * cm_int  # Eq. (14)

        # the model: CoP regulator (Eqs. 2-10) and forward dynamics, push included
        copr_law = self.copr.law(ca.vertcat(qm, vm), tau_m, x_CM_des=cm_des)
        forces = self._model_force(clock)
        Q_m = ca.DM.zeros(2, 1)
        f_m = 0
        for d, f in zip(self._model_pushes(), forces):
            Q_m = Q_m + self.tracked.fn.point1(qm, vm, d.at)[2][0, :].T * f
            f_m = f_m + f
        am = self.tracked.fn.forward_dynamics(qm, vm, tau_m, Q_m)
        # Eq. (13) as printed, without the push: the robot receives its own push
        # physically, so feeding the model's push forward would apply it twice.
        am_ff = self.tracked.fn.forward_dynamics(qm, vm, tau_m, ca.DM.zeros(2, 1))

        # operating points, Eq. (13): the model's acceleration is the desired one
        Pm, dPm, Jm, dJm_v = self.model_points(qm, vm)
        Pr, dPr, Jr, dJr_v = self.robot_points(q, v)
        Pdd_m = dJm_v + ca.mtimes(Jm, am_ff)
        e, de = Pm - Pr, dPm - dPr

        # Eq. (15)
        Mr = self.model.fn.M(q)
        Nr = self.model.fn.N(q, v)
        Jbar = generalized_inverse(Jr, Mr, self.inverse_damping)
        b = Pdd_m - dJr_v + ca.mtimes(ca.DM(self.Kp), e) + ca.mtimes(ca.DM(self.Kd), de)
        tau = Nr + ca.mtimes(Mr, ca.mtimes(Jbar, b))

        com_r = self.model.fn.com(q, v)[0]
        zdot = ca.vertcat(vm, am, copr_law.zdot, com_r[0], 1.0)

        cop_m, fn_m, _, com_m = self.tracked.fn.outputs(qm, vm, tau_m, Q_m, ca.vertcat(f_m, 0))
        info = {
            "model_cop_m": cop_m,
            "model_f_normal_N": fn_m,
            "model_com_x_m": com_m[0],
            "model_cm_des_m": cm_des,
            "cm_integral_ms": cm_int,
        }
        names = ("hip_x", "hip_z", "head_x", "head_z")
        for i, nm in enumerate(names):
            info[f"model_{nm}_m"] = Pm[i]
            info[f"robot_{nm}_m"] = Pr[i]
            info[f"e_{nm}_m"] = e[i]
            info[f"de_{nm}_mps"] = de[i]
        for i in range(2):
            info[f"model_q{i}_rad"] = qm[i]
            info[f"model_v{i}_radps"] = vm[i]
            info[f"model_tau{i}_Nm"] = tau_m[i]
        for k, val in copr_law.info.items():
            info[f"model_{k}"] = val
        return Law(tau=tau, zdot=zdot, info=info)
