"""The MuJoCo engine: ``run(trial) -> Trajectory`` with the chain standing on a box foot.

The model is :func:`lab.core.mjcf.build_spec` of the trial's chain and
:class:`~lab.core.contact.Contact`, stepped by MuJoCo's semi-implicit Euler at the
trial's ``dt``.  What the controller measures is the chain's joint angles and rates,
``q[0]`` relative to the foot (an ankle encoder), never the foot's pose.

* Continuous controllers: the law is compiled once (:mod:`lab.sim.engines.mujoco_law`)
  and evaluated at every step on buffers bound to MuJoCo's state; its torque is held
  over the step, its internal state advanced by RK4 sub-steps.  With imperfect
  sensing, actuation or a latency the law sees the measurement of
  :class:`~lab.sim.imperfections.Measurement`, refreshed every control period.
* Sampled controllers run at their period through the lab engine's sampled loop (the
  same latency queue and imperfections), the torque held between samples.
* An :class:`~lab.core.disturbances.Impulse` is a constant force over its ``pulse_s``
  (``Contact.pulse_s`` if it declares none), a :class:`~lab.core.disturbances.Push`
  a force for its duration, both at the point ``at`` of the link (``xfrc_applied``).

Two verdicts: ``Trajectory.failure`` is the paper's rule (``trial.criteria``) on
MuJoCo's contact forces at every step; ``meta["physics"]`` is what happened (see
:func:`physics_verdict`).  A MuJoCo instability (its warnings of a bad acceleration,
position or velocity, or a NaN) ends the trial: the failure is ``simulator`` unless a
verdict failed earlier, and ``meta["simulator_failure_s"]`` says when (else None).
"""

from __future__ import annotations

from dataclasses import asdict, replace

import mujoco
import numpy as np

from lab.core.disturbances import Impulse, Push
from lab.core.humanoid import Humanoid
from lab.sim import rollout
from lab.sim.engines import mujoco_robot
from lab.sim.engines.mujoco_law import law_step, z_substeps
from lab.sim.engines.mujoco_verdict import physics_verdict, step_monitor
from lab.sim.engines.mujoco_world import World
from lab.sim.imperfections import Measurement, latency_budget_s
from lab.sim.sampling import commander, hold_info, record_stride, sample_loop
from lab.sim.trajectory import Trajectory


def run(trial, *, welded: bool = False) -> Trajectory:
    """Simulate ``trial`` (a :class:`~lab.sim.trial.Trial`) in MuJoCo.  ``welded=True``
    fixes the foot to the world (nothing touches the ground: the lab engine's setting,
    for comparing the two integrators).  MuJoCo's warnings go into the trial's
    ``meta["mujoco_warnings"]``, not to the terminal and its log file."""
    if not isinstance(welded, bool):
        raise ValueError(f"welded = {welded!r} is not allowed: it must be true or false")
    if isinstance(trial.model, Humanoid):  # a floating-base robot: its own trial loop
        if welded:
            raise ValueError("welded = True is not allowed for a robot: its feet stand free")
        return mujoco_robot.run(trial)
    before = mujoco.get_mju_user_warning()
    warnings: list[str] = []
    mujoco.set_mju_user_warning(warnings.append)
    try:
        traj = _run(trial, welded)
    finally:
        mujoco.set_mju_user_warning(before)
    traj.meta["mujoco_warnings"] = warnings
    return traj


def _run(trial, welded: bool) -> Trajectory:
    model, ctrl, contact, dt = trial.model, trial.controller, trial.contact, trial.dt
    contact.check_step(dt)
    n_steps, x0 = trial.n_steps, np.asarray(trial.x0, dtype=float)
    tm = trial.timing
    period, lat_s, sensing, queue, n_sub = tm.period_s, tm.latency_s, tm.sensing, tm.queue, tm.n_sub
    sampled = ctrl.kind == "sampled"
    k = record_stride(n_steps, dt, trial.record_dt, queue.piece_steps(n_sub) if sampled else 0)
    forces, channels = _forces(model, trial.disturbances, contact, n_steps, dt)
    world = World(
        model.params, contact, trial.criteria.foot_m, dt, n_steps, k, welded, forces
    )
    world.channels = (model, *channels)
    world.reset(x0)
    ideal = sensing.ideal and trial.actuation.ideal and not lat_s
    actuator = None if trial.actuation.ideal else _Actuator(model, trial.actuation, x0, dt)
    stopped = None
    if sampled:
        info, stopped = _run_sampled(trial, world, x0, n_sub, k, queue, sensing, period, actuator)
    else:
        info = _run_continuous(trial, world, x0, k, ideal, sensing, period, actuator)
    j_end = n_steps if stopped is None else stopped * k
    if world.bad_step is not None:
        j_end = world.bad_step
    else:
        world.finish(j_end)
    return _trajectory(trial, world, k, j_end, info, welded, period, lat_s)


class _Actuator:
    """The lab's actuator between command and joint: the torque limit, then a
    first-order lag with a rate limit (explicit Euler at ``dt``)."""

    def __init__(self, model, actuation, x0, dt):
        self.lim, self.rate = actuation.limits(model.nu)
        self.lag, self.dt = actuation.lag_s, dt
        nq = model.nq
        self.tau_a = np.clip(model.bias(x0[:nq], np.zeros(nq)), -self.lim, self.lim)

    def __call__(self, out: np.ndarray, cmd: np.ndarray) -> None:
        sat = np.clip(cmd, -self.lim, self.lim)
        if self.lag:
            rate = np.clip((sat - self.tau_a) / self.lag, -self.rate, self.rate)
            self.tau_a = self.tau_a + self.dt * rate
            out[:] = self.tau_a
        else:
            out[:] = sat


def _forces(model, disturbances, contact, n_steps, dt):
    """The disturbances as per-step forces: ``[(link, arm from its CoM [m], fx)]``, and
    the lab's channels ``(W, at, fx)`` of the same forces (for the welded foot's rule)."""
    out = []
    ds = [d for d in disturbances if d is not None]
    W = np.zeros((model.nq, max(len(ds), 1)))
    at = np.zeros(max(len(ds), 1))
    fxs = np.zeros((max(len(ds), 1), n_steps))
    for c, d in enumerate(ds):
        if not isinstance(d, (Impulse, Push)):
            raise ValueError(f"disturbance = {d!r} is not allowed: use lab.Impulse or lab.Push")
        if isinstance(d, Impulse) and d.pulse_s is None:
            d = replace(d, pulse_s=contact.pulse_s)  # noqa: PLW2901 - the pulse MuJoCo feels
        i = model.check_link(d.link)
        link = model.params.links[i]
        fx = d.per_step(n_steps, dt)[0]
        out.append((i, (d.at - link.com_frac) * link.length_m, fx))
        W[i, c], at[c], fxs[c] = 1.0, d.at, fx
    return out, (W, at, fxs)


def _bind(fn, arrays_in, arrays_out):
    """``fn``'s evaluation on the given arrays (each bound once, read and written in
    place); returns the call and the bindings (kept alive with it)."""
    buf, ev = fn.buffer()
    views = [memoryview(a) for a in arrays_in], [memoryview(a) for a in arrays_out]
    for i, v in enumerate(views[0]):
        buf.set_arg(i, v)
    for i, v in enumerate(views[1]):
        buf.set_res(i, v)
    return ev, (buf, views, arrays_in, arrays_out)


def _run_continuous(trial, world, x0, k, ideal, sensing, period, actuator):
    ctrl, d, off, nq = trial.controller, world.d, world.off, world.n
    fn, names = law_step(ctrl, trial.dt, z_substeps(ctrl, trial.dt, x0))
    z = np.ascontiguousarray(ctrl.initial_state(x0), dtype=float).ravel().copy()
    zn = z.copy()
    infos = [np.zeros(fn.nnz_out(2 + i)) for i in range(len(names))]
    n_rec = trial.n_steps // k + 1
    info_rec = {name: np.full(n_rec, np.nan) for name in names}
    sample = actuate = None
    if ideal:
        ins, tau_out = [d.qpos[off:], d.qvel[off:], z], d.qfrc_applied[off:]
    else:
        y = np.array(x0, dtype=float)
        yq, yv = y[:nq].copy(), y[nq:].copy()
        ins, tau_out = [yq, yv, z], np.zeros(nq)
        meas = Measurement(sensing, nq, period, x_before=x0)
        n_sub = int(round(period / trial.dt))

        def sample(j):
            if j % n_sub == 0:
                x = np.concatenate([d.qpos[off:], d.qvel[off:]])
                y = meas.observe(x)
                yq[:], yv[:] = y[:nq], y[nq:]

        applied = d.qfrc_applied[off:]

        def actuate(j):
            if actuator is None:
                applied[:] = tau_out
            else:
                actuator(applied, tau_out)

    ev, keep = _bind(fn, ins, [tau_out, zn, *infos])

    def on_record(j):
        if j % k == 0:
            for name, buf in zip(names, infos):
                info_rec[name][j // k] = buf[0]

    j = world.run(0, trial.n_steps, ev, z, zn, on_record, actuate, sample)
    if world.bad_step is None:  # the law at the last state
        if sample is not None:
            sample(j)
        ev()
        if actuate is not None:
            actuate(j)
        world.T[j] = d.qfrc_applied[off:]
        if j % k == 0:
            on_record(j)
    del keep
    return info_rec


def _run_sampled(trial, world, x0, n_sub, k, queue, sensing, period, actuator):
    ctrl, n_steps, nq, off = trial.controller, trial.n_steps, world.n, world.off
    ctrl.reset(x0)
    meas = None if sensing.ideal else Measurement(sensing, nq, period, x_before=x0)
    applied = world.d.qfrc_applied[off:]

    def roll(xs, y, u, a, b, p):
        if world.bad_step is None:
            if actuator is None:
                applied[:] = u
            act = None if actuator is None else (lambda j: actuator(applied, u))
            world.run(a, b, actuate=act)
        steps = np.arange(a // k + 1, b // k + 1) * k
        seg = np.hstack([world.Q[steps, off:], world.V[steps, off:]]).T
        return seg, np.zeros((4, len(steps)))

    stop_rule = None
    if trial.stop_on_failure:
        stop_rule = trial.criteria if world.welded else rule_criteria(trial.criteria)

    def stop(X, mon, r0, r1):
        if world.bad_step is not None:
            return True
        if stop_rule is None:
            return False
        t, q, v, m = _records(world, k, r0 * k, r1 * k)
        return stop_rule.evaluate(t, q, v, m, check_rest=False)[0] is not None

    _, _, _, _, infos, stopped = sample_loop(
        np.asarray(x0, dtype=float),
        n_steps,
        n_sub,
        k,
        2 * nq,
        nq,
        np.zeros((1, n_steps)),
        None,
        roll,
        (lambda x: x) if meas is None else meas.observe,
        commander(ctrl, trial.dt),
        queue,
        stop,
    )
    info = hold_info(infos, n_steps // k, k, n_sub)
    return info, (None if world.bad_step is not None else stopped)


def rule_criteria(criteria):
    """The paper's rule on real contact forces: their CoP cannot pass the sole's edge
    nor their ratio the friction cone, so reaching either (within ``cop_tol_m`` of the
    edge, within 0.1 % of the friction coefficient) is the rule's failure."""
    lo, hi = criteria.foot_m
    tol = criteria.cop_tol_m
    friction = None if criteria.friction is None else 0.999 * criteria.friction
    return replace(criteria, foot_m=(lo + 2 * tol, hi - 2 * tol), friction=friction)


def _records(world, k, j0, j1):
    """(t, q, v, monitor) of the records at steps ``j0, j0 + k, ..., j1``."""
    steps = np.arange(j0, j1 + 1, k)
    off = world.off
    t = steps * world.dt
    q, v = world.Q[steps, off:], world.V[steps, off:]
    cop, fn, ft = step_monitor(world, j0, max(j1, j0 + 1))
    mon = _reduce(cop, fn, ft, k, len(steps) - 1)
    return t, q, v, mon


def _reduce(cop, fn, ft, k, n):
    """Per-interval extremes (``lab.sim.rollout.MONITOR_NAMES``) of per-step values."""
    with np.errstate(invalid="ignore", divide="ignore"):
        slip = np.abs(ft / fn)
    groups = [a[: n * k].reshape(n, k) for a in (cop, cop, fn, slip)]
    reducers = [np.fmin, np.fmax, np.fmin, np.fmax]
    vals = [f.reduce(g, axis=1) if n else np.zeros(0) for f, g in zip(reducers, groups)]
    return dict(zip(rollout.MONITOR_NAMES, vals))


def _trajectory(trial, world, k, j_end, info, welded, period, lat_s):
    n_rec = trial.n_steps // k + 1
    steps = np.arange(n_rec) * k
    off = world.off
    t = steps * trial.dt
    q, v, tau = world.Q[steps, off:], world.V[steps, off:], world.T[steps]
    cop_s, fn_s, ft_s = step_monitor(world, 0, trial.n_steps)
    monitor = _reduce(cop_s, fn_s, ft_s, k, n_rec - 1)
    if welded:  # the rule's CoP and forces of Eqs. (4)-(5), as the lab engine records them
        cop, f_n, f_t = cop_s[steps], fn_s[steps], ft_s[steps]
    else:
        cop, f_n, f_t = world.rec["cop"], world.rec["f_normal"], world.rec["f_tangent"]
    rule = trial.criteria if welded else rule_criteria(trial.criteria)
    complete = j_end == trial.n_steps
    failure, t_fail, detail = rule.evaluate(t, q, v, monitor, check_rest=complete)
    if failure == "cop" and not welded:
        detail = f"the contact forces' CoP within {trial.criteria.cop_tol_m:g} m of the edge"
    physics = physics_verdict(world, trial.criteria, trial.contact, k, j_end)
    t_bad = None if world.bad_step is None else world.bad_step * trial.dt
    if t_bad is not None and (t_fail is None or t_fail >= t_bad):
        # a failure before the breakdown stands: it was seen on states still trusted
        failure, t_fail = "simulator", t_bad
        detail = f"MuJoCo reset the data: {world.warned()}"
    info = dict(info)
    info.update(physics.pop("per_record"))
    return Trajectory(
        t=t,
        q=q,
        v=v,
        tau=tau,
        cop=cop,
        f_normal=f_n,
        f_tangent=f_t,
        com=world.rec["com"],
        info=info,
        failure=failure,
        failure_time=t_fail,
        failure_detail=detail,
        monitor=monitor,
        meta={
            "engine": "mujoco",
            "dt": trial.dt,
            "t_final": trial.t_final,
            "record_dt": k * trial.dt,
            "sensing": asdict(trial.sensing),
            "actuation": asdict(trial.actuation),
            "latency": trial.latency,
            "latency_s": lat_s,
            "control_period_s": period,
            "budget_s": latency_budget_s(trial.latency, period) if period else None,
            "contact": trial.contact.as_dict(),
            "welded": welded,
            "simulator_failure_s": t_bad,
            **physics,
        },
    )
