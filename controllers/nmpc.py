"""Shrinking-horizon nonlinear recovery: the bound's NLP as a controller (beyond the paper).

The paper's controllers react through fixed laws; the recoverability bound
(:mod:`lab.analysis.bound`) shows how much more a torque history planned through the full
nonlinear dynamics can recover.  This controller plans such a history online:

* at rest it is ``lqr_sat`` (Eq. 2 with the ankle clamped by Eq. 5);
* once the state leaves rest (any angle or rate above ``trigger``) at time t0 it
  solves :class:`lab.trajopt.planner.RecoveryPlanner`'s NLP from the measured state: least
  effort back to upright rest at t0 + ``horizon_s``, with margins on the foot, the
  normal force and the joint ranges;
* every ``replan_s`` it solves again from the measured state to the same end time
  (shrinking horizon, warm-started from the last plan), while at least
  ``min_replan_s`` remain;
* between replans it tracks the plan by computed torque,
  ``tau = tau_plan + M(q) (K_p (q_plan - q) + K_d (v_plan - v))`` (Eq. 1), with the
  ankle torque clamped so that the CoP of Eq. (5) stays ``clamp_margin_m`` inside the
  foot and the other joints clipped to ``torque_limit_Nm``;
* after the end time it is ``lqr_sat`` again.

The NLP solve is not real time here (docs/layers.md has the wall times per plan on
the lab's machine); the simulator does not charge solve time to the robot.  ``info`` records
each sample's solve time and solver success so that a study can show them.
"""

from __future__ import annotations

import numpy as np

from controllers.base import Command, SampledController
from controllers.lqr import lqr_gain
from controllers.registry import register
from lab.core.params import HIP_TORQUE_LIMIT_NM
from lab.trajopt.planner import RecoveryPlanner, plan_torque, tracking_function


@register("nmpc")
class RecoveryNMPC(SampledController):
    """Shrinking-horizon nonlinear recovery planner with computed-torque tracking."""

    kind = "sampled"

    def __init__(
        self,
        model,
        period_s: float = 2e-4,
        replan_s: float = 0.25,
        min_replan_s: float = 1.0,
        horizon_s: float = 3.0,
        intervals: int = 60,
        foot_m=(-0.1, 0.1),
        foot_margin_m: float = 0.01,
        clamp_margin_m: float = 1e-3,
        normal_margin: float = 0.15,
        joint_margin_rad: float = 0.05,
        torque_limit_Nm: float = HIP_TORQUE_LIMIT_NM,
        omega_rps: float = 10.0,
        trigger: float = 1e-3,
        Q=None,
        R=None,
    ):
        for name, val in (
            ("period_s", period_s),
            ("replan_s", replan_s),
            ("omega_rps", omega_rps),
            ("trigger", trigger),
        ):
            if not np.isfinite(val) or val <= 0:
                raise ValueError(f"{name} = {val!r} is not allowed: it must be > 0")
        lo, hi = (float(f) for f in foot_m)
        if not lo + clamp_margin_m < 0.0 < hi - clamp_margin_m:
            raise ValueError(
                f"foot_m = {foot_m!r} is not allowed with clamp_margin_m = {clamp_margin_m!r}"
            )
        self.model = model
        self.period_s = float(period_s)
        self.replan_s = float(replan_s)
        self.min_replan_s = float(min_replan_s)
        self.horizon_s = float(horizon_s)
        self.trigger = float(trigger)
        self.K = lqr_gain(model, Q, R)
        w = float(omega_rps)
        clamp_foot = (lo + clamp_margin_m, hi - clamp_margin_m)
        self._track = tracking_function(model, clamp_foot, torque_limit_Nm, w * w, 2.0 * w)
        self._zero = np.zeros(model.nq)
        self.planner = RecoveryPlanner(
            model,
            horizon_s=horizon_s,
            intervals=intervals,
            foot_m=foot_m,
            foot_margin_m=foot_margin_m,
            normal_margin=normal_margin,
            joint_margin_rad=joint_margin_rad,
            torque_limit_Nm=torque_limit_Nm,
        )
        self.reset(np.zeros(model.nx))

    def reset(self, x0) -> None:
        self._plan = None
        self._t_end = None
        self._next_replan = np.inf
        self._ref = None

    def _replan(self, t, x):
        plan = self.planner.plan(t, x, previous=self._plan, horizon_s=self._t_end - t)
        self._plan = plan
        self._next_replan = t + self.replan_s
        # feed-forward and reference at mid-period of each sample until the plan ends
        # (the mid-period value makes the hold second order in the period)
        k = np.arange(int(np.ceil((self._t_end - t) / self.period_s)) + 1)
        ts = t + (k + 0.5) * self.period_s
        q, v, _ = plan.state_at(ts)
        self._ref = (t, plan_torque(self.model, plan, ts), q, v)
        return plan

    def _lqr_sat(self, x):
        return np.array(self._track(x, -self.K @ x, x[: self.model.nq], x[self.model.nq :]))

    def control(self, t, x) -> Command:
        x = np.asarray(x, dtype=float)
        info = {"planning": 0.0, "solve_s": 0.0, "plan_ok": np.nan}
        if self._t_end is None:
            if np.abs(x).max() < self.trigger:
                return Command(u=self._lqr_sat(x).ravel(), info=info)
            self._t_end = t + self.horizon_s
            self._next_replan = t
        if t >= self._t_end - 1e-12:
            return Command(u=self._lqr_sat(x).ravel(), info=info)
        if t >= self._next_replan - 1e-12 and (
            self._plan is None or self._t_end - t >= self.min_replan_s
        ):
            plan = self._replan(t, x)
            info.update(solve_s=plan.solve_s, plan_ok=float(plan.success))
        t_ref, tau_ff, q_ref, v_ref = self._ref
        k = min(int(round((t - t_ref) / self.period_s)), len(tau_ff) - 1)
        u = np.array(self._track(x, tau_ff[k], q_ref[k], v_ref[k])).ravel()
        info["planning"] = 1.0
        return Command(u=u, info=info)
