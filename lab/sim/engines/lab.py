"""The lab's own engine: fixed-step RK4 compiled with CasADi, the ankle pinned to the
ground and the paper's foot rule (:mod:`lab.core.failure`).

``run(trial) -> Trajectory`` takes one of three paths (see :mod:`controllers.base`):

* continuous, ideal: the closed loop, internal controller state included, is one
  compiled RK4 rollout (:mod:`lab.sim.rollout`); stiff internal states such as the CoP
  regulator's integrated torque (K_tau = 1e4) are integrated together with the plant;
* sampled, ideal: ``control(t, x)`` every ``period_s``, the plant in between a compiled
  rollout with the torque held (zero-order hold), through
  :func:`lab.sim.sampling.sample_loop` with the trial's latency queue;
* imperfect (any controller): sampled measurement, imperfect sensing and actuation
  (:mod:`lab.sim.imperfections`): a continuous controller as one compiled rollout
  over the control samples, a sampled one through the same loop.

Failure detection runs vectorised over the finished trajectory.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from lab.sim import rollout
from lab.sim.imperfections import Measurement, latency_budget_s
from lab.sim.sampling import commander, decimate, hold_info, record_stride, sample_loop, stopper
from lab.sim.trajectory import Trajectory

# The chain stands on the paper's foot rule, not on a foot body: no contact to check.
FOOT = False

# Continuous controllers under imperfect sensing run as one compiled rollout over the
# control samples (lab.sim.rollout.measured_samples); False runs the same trial
# through the Python loop over samples, which the tests use as an independent second
# implementation.
COMPILED_MEASUREMENT = True


def at_records(fx: np.ndarray, k: int) -> np.ndarray:
    """The force acting from each recorded sample on (the last one holds)."""
    rec = fx[:, ::k]
    return np.hstack([rec, rec[:, -1:]])


def run(trial) -> Trajectory:
    """The trial in the lab's engine (see the module docstring)."""
    model, controller, dt, n_steps = trial.model, trial.controller, trial.dt, trial.n_steps
    tm = trial.timing
    W, at, fx, p = trial.channels()
    n_ch = W.shape[1]
    stop = trial.criteria if trial.stop_on_failure else None
    if not (tm.sensing.ideal and trial.actuation.ideal):
        X, tau, mon, info, k = _run_imperfect(trial, tm, fx, p, W, at, stop)
        cop, f_n, f_t, com = info.pop("_cop"), info.pop("_fn"), info.pop("_ft"), info.pop("_com")
    elif controller.kind == "continuous":
        X, tau, mon, info, cop, f_n, f_t, com, k = _continuous(trial, fx, p, W, at)
    else:
        k_fine = record_stride(n_steps, dt, trial.record_dt, tm.queue.piece_steps(tm.n_sub))
        X, tau, mon, info = _sampled(trial, tm, fx, p, W, at, k_fine, stop)
        k = record_stride(n_steps, dt, trial.record_dt)
        if k % k_fine:
            k = k_fine
        X, tau, mon, info = decimate(X, tau, mon, info, k // k_fine)
        n_rec = n_steps // k
        _, _, out_fn = rollout.plant(model, dt, n_ch)
        outputs = rollout.mapped(out_fn, n_rec + 1, model, ("pout", dt, n_ch))
        cop, f_n, f_t, com = outputs(X, tau.T, at_records(fx, k), W, at)
        cop, f_n, f_t = (np.array(o).ravel() for o in (cop, f_n, f_t))
        com = np.array(com).T

    t = np.arange(X.shape[1]) * (k * dt)
    nq = model.nq
    q, v = X[:nq].T, X[nq : 2 * nq].T
    monitor = dict(zip(rollout.MONITOR_NAMES, mon))
    failure, t_fail, detail = trial.criteria.evaluate(t, q, v, monitor)
    period = tm.period_s
    return Trajectory(
        t=t,
        q=q,
        v=v,
        tau=tau,
        cop=cop,
        f_normal=f_n,
        f_tangent=f_t,
        com=com,
        info=info,
        failure=failure,
        failure_time=t_fail,
        failure_detail=detail,
        monitor=monitor,
        meta={
            "dt": dt,
            "t_final": trial.t_final,
            "record_dt": k * dt,
            "sensing": asdict(trial.sensing),
            "actuation": asdict(trial.actuation),
            "latency": trial.latency,
            "latency_s": tm.latency_s,
            "control_period_s": period,
            "budget_s": latency_budget_s(trial.latency, period) if period else None,
            "engine": "lab",
        },
    )


def _continuous(trial, fx, p, W, at):
    """The ideal continuous trial: one compiled rollout of plant and controller."""
    model, controller, dt, x0 = trial.model, trial.controller, trial.dt, trial.x0
    n_ch = W.shape[1]
    k = record_stride(trial.n_steps, dt, trial.record_dt)
    n_rec = trial.n_steps // k
    pair = rollout.owner(controller, model)
    chunk, out_fn, info_names = rollout.continuous(controller, model, k, dt, n_ch)
    roll = rollout.mapped_accum(chunk, n_rec, pair, ("chunk", dt, n_ch, k))
    z0 = np.asarray(controller.initial_state(x0), dtype=float).ravel()
    xs0 = np.concatenate([x0, z0])
    X, mon = roll(xs0, fx, p, W, at)
    X = np.hstack([xs0[:, None], np.array(X)])
    mon = np.array(mon)
    _, jump, _ = rollout.plant(model, dt, n_ch)
    for s in np.flatnonzero(p.any(axis=0)[::k]):  # record the state after an impulse
        X[: model.nx, s] = np.array(jump(X[: model.nx, s], p[:, s * k], W, at)).ravel()
    outputs = rollout.mapped(out_fn, n_rec + 1, pair, ("out", dt, n_ch))
    out = outputs(X, at_records(fx, k), W, at)
    tau = np.array(out[0]).T
    info = {k_: np.array(o).ravel() for k_, o in zip(info_names, out[5:])}
    cop, f_n, f_t = (np.array(o).ravel() for o in out[1:4])
    com = np.array(out[4]).T
    return X, tau, mon, info, cop, f_n, f_t, com, k


def _sampled(trial, tm, fx, p, W, at, k, stop):
    """Zero-order hold: call ``control`` every period, roll the plant in between.
    ``stop``: the failure criteria that end the trial early, or None."""
    model, controller, dt, x0 = trial.model, trial.controller, trial.dt, trial.x0
    n_ch = W.shape[1]
    n_steps = fx.shape[1]
    chunk = rollout.plant_chunk(model, dt, n_ch, k)
    _, jump, _ = rollout.plant(model, dt, n_ch)
    controller.reset(x0)

    def roll(x, y, u, a, b, p_):
        fn = rollout.mapped_accum(chunk, (b - a) // k, model, ("pchunk", dt, n_ch, k))
        return fn(x, u, fx[:, a:b], p_[:, a:b], W, at)

    X, _, U, mon, infos, stopped = sample_loop(
        x0,
        n_steps,
        tm.n_sub,
        k,
        model.nx,
        model.nu,
        p,
        lambda x, pk: jump(x, pk, W, at),
        roll,
        lambda x: x,
        commander(controller, dt),
        tm.queue,
        stopper(stop, model.nq, k, dt),
    )
    tau = U.T.copy()
    if stopped is not None:  # after a stop: the rest of the record is not simulated
        tau[stopped:] = np.nan
    info = hold_info(infos, n_steps // k, k, tm.n_sub)
    return X, tau, mon, info


@dataclass
class _Imperfect:
    """Everything an imperfect trial needs, set up once (see :func:`_run_imperfect`)."""

    model: Any
    controller: Any
    continuous: bool
    x0: np.ndarray
    fx: np.ndarray
    p: np.ndarray
    W: np.ndarray
    at: np.ndarray
    dt: float
    n_sub: int  # simulation steps per control period
    k: int  # simulation steps per record
    act: np.ndarray  # [torque limit; rate limit; 1 / lag]
    lagged: bool
    meas: Measurement
    owner: Any  # the compile cache's owner
    key: tuple

    @property
    def n_steps(self) -> int:
        return self.fx.shape[1]

    def start(self) -> np.ndarray:
        """[x0; z0; tau_a0]: the robot stood still at x0 before the trial, so the
        controller and the actuator start there."""
        m, nq = self.model, self.model.nq
        z0 = np.zeros(0)
        if self.continuous:
            z0 = np.asarray(self.controller.initial_state(self.x0), float).ravel()
        lim = self.act[: m.nu]
        hold = np.clip(m.bias(self.x0[:nq], np.zeros(nq)), -lim, lim)
        return np.concatenate([self.x0, z0, hold if self.lagged else np.zeros(0)])


def _run_imperfect(trial, tm, fx, p, W, at, stop=None):
    """Sampled measurement, imperfect sensing and actuation (:mod:`lab.sim.imperfections`).

    Every control period the controller sees ``Measurement.observe(x)``; continuous
    controllers keep integrating their own state with the plant, the measurement held.
    Returns ``(X, tau, monitor, info, k)`` on the common record.
    """
    model, controller, dt, actuation = trial.model, trial.controller, trial.dt, trial.actuation
    continuous = controller.kind == "continuous"
    n_steps, n_ch = fx.shape[1], W.shape[1]
    limits = actuation.limits(model.nu)
    lagged = actuation.lag_s > 0
    s = _Imperfect(
        model=model,
        controller=controller,
        continuous=continuous,
        x0=trial.x0,
        fx=fx,
        p=p,
        W=W,
        at=at,
        dt=dt,
        n_sub=tm.n_sub,
        k=record_stride(n_steps, dt, trial.record_dt, tm.queue.piece_steps(tm.n_sub)),
        act=np.concatenate([*limits, [1.0 / actuation.lag_s if lagged else 0.0]]),
        lagged=lagged,
        meas=Measurement(tm.sensing, model.nq, tm.period_s, x_before=trial.x0),
        owner=rollout.owner(controller, model) if continuous else model,
        key=("measured", dt, n_ch, lagged),
    )
    if continuous and COMPILED_MEASUREMENT and n_steps % s.n_sub == 0:
        X, Y, U, mon, infos = _imperfect_compiled(s)
    else:
        X, Y, U, mon, infos = _imperfect_loop(s, stop, tm.queue)
    return _imperfect_outputs(s, X, Y, U, mon, infos, trial.record_dt)


def _imperfect_loop(s: _Imperfect, stop, queue):
    """The Python loop over control samples (any controller),
    :func:`lab.sim.sampling.sample_loop` on the measured rollout."""
    m = s.model
    n_ch = s.W.shape[1]
    step, _, _ = rollout.measured(m, s.controller if s.continuous else None, s.dt, n_ch, s.lagged)
    xs = s.start()
    chunk = rollout.measured_chunk(step, len(xs), n_ch, s.k, s.owner, s.key)
    _, jump, _ = rollout.plant(m, s.dt, n_ch)
    if s.continuous:  # its command is inside the rollout; nothing to call

        def command(k0, y):
            return np.zeros(m.nu), None

    else:
        s.controller.reset(s.x0)
        command = commander(s.controller, s.dt)

    def roll(x, y, u, a, b, p_):
        fn = rollout.mapped_accum(chunk, (b - a) // s.k, s.owner, ("mchunk", s.key, s.k))
        return fn(x, y, u, s.act, s.fx[:, a:b], p_[:, a:b], s.W, s.at)

    X, Y, U, mon, infos, _ = sample_loop(
        xs,
        s.n_steps,
        s.n_sub,
        s.k,
        m.nx,
        m.nu,
        s.p,
        lambda x, pk: jump(x, pk, s.W, s.at),
        roll,
        s.meas.observe,
        command,
        queue,
        None if s.continuous else stopper(stop, m.nq, s.k, s.dt),
    )
    return X, Y, U, mon, infos


def _imperfect_compiled(s: _Imperfect):
    """The same trial for a continuous controller, with no Python per sample: the
    delay line, the noise and the rates are inside the rollout."""
    m, meas = s.model, s.meas
    nq, nx = m.nq, m.nx
    n_samples = s.n_steps // s.n_sub
    fd = meas.s.velocity == "finite_difference"
    sample = rollout.measured_samples(
        m, s.controller, s.dt, s.W.shape[1], s.n_sub, s.k, meas.n_delay, fd, s.lagged, meas.T
    )
    # the same draws, in the same order, as Measurement.observe
    noise = np.empty((nx, n_samples))
    for j in range(n_samples):
        noise[:nq, j] = meas.rng.normal(0.0, 1.0, nq) * meas.s.noise_q_rad
        noise[nq:, j] = meas.rng.normal(0.0, 1.0, nq) * meas.s.noise_v_radps
    aug0 = np.concatenate([s.start(), np.tile(s.x0, meas.n_delay), s.x0[:nq]])
    roll = rollout.mapped_accum(
        sample, n_samples, s.owner, ("msample", s.key, s.n_sub, s.k, meas.n_delay, fd)
    )
    aug, Xs, mon, Y = (np.array(a) for a in roll(aug0, noise, s.act, s.fx, s.p, s.W, s.at))
    X = np.hstack([Xs, aug[: Xs.shape[0], -1:]])
    Y = np.hstack([np.repeat(Y, s.n_sub // s.k, axis=1), Y[:, -1:]])
    return X, Y, np.zeros((m.nu, X.shape[1])), mon, []


def _imperfect_outputs(s: _Imperfect, X, Y, U, mon, infos, record_dt):
    """Torques, CoP, forces and info on the records, then the common record stride."""
    m = s.model
    _, out_fn, info_names = rollout.measured(
        m, s.controller if s.continuous else None, s.dt, s.W.shape[1], s.lagged
    )
    n_rec = X.shape[1] - 1
    outputs = rollout.mapped(out_fn, n_rec + 1, s.owner, ("mout", s.key))
    out = outputs(X, Y, U, s.act, at_records(s.fx, s.k), s.W, s.at)
    info = {name: np.array(o).ravel() for name, o in zip(info_names, out[5:])}
    if infos:  # a sampled controller's info, held over each period
        info.update(hold_info(infos, n_rec, s.k, s.n_sub))
    for i in range(m.nx):
        info[f"y{i}"] = Y[i]
    info["_cop"], info["_fn"], info["_ft"] = (np.array(o).ravel() for o in out[1:4])
    info["_com"] = np.array(out[4]).T
    tau = np.array(out[0]).T
    k_out = record_stride(s.n_steps, s.dt, record_dt)
    r = k_out // s.k if k_out % s.k == 0 else 1
    X, tau, mon, info = decimate(X, tau, mon, info, r)
    return X, tau, mon, info, s.k * r
