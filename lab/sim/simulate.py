"""Fixed-step closed-loop simulation -> :class:`Trajectory`.

Both controller kinds are served (see :mod:`controllers.base`):

* continuous: the closed loop, internal controller state included, is one compiled
  RK4 rollout (:mod:`lab.sim.rollout`); stiff internal states such as the CoP
  regulator's integrated torque (K_tau = 1e4) are integrated together with the plant.
* sampled: ``control(t, x)`` is called every ``period_s``; between samples the plant
  runs as a compiled rollout with the torque held (zero-order hold).  One loop over
  the control samples (:func:`_sample_loop`) serves the ideal and the imperfect
  trials, and holds the queue of commands a latency delays (``latency=``).

Failure detection runs vectorised over the finished trajectory (:mod:`lab.core.failure`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import pandas as pd

from lab.core.disturbances import Impulse, Push
from lab.core.failure import FailureCriteria
from lab.core.params import check_positive
from lab.sim import rollout
from lab.sim.imperfections import (
    Actuation,
    Measurement,
    Sensing,
    check_latency,
    latency_budget_s,
    latency_seconds,
)

# The most steps one trial may take: the per-step disturbance channels are arrays of
# this length (80 MB each at 10^7), and 10^7 RK4 steps are about a minute and a half of
# compiled rollout; the lab's trials are 5 * 10^4.
MAX_STEPS = 10**7


@dataclass
class Trajectory:
    """A simulated trial.  Arrays are indexed by recorded sample ``k`` at ``t[k]``
    (the state just after any impulse landing at ``t[k]``);
    ``monitor`` holds per-interval extremes over every simulation step (see
    :meth:`lab.core.failure.FailureCriteria.evaluate`)."""

    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    tau: np.ndarray
    cop: np.ndarray
    f_normal: np.ndarray
    f_tangent: np.ndarray
    com: np.ndarray
    info: dict[str, np.ndarray]
    failure: str | None
    failure_time: float | None
    failure_detail: str = ""
    monitor: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def recovered(self) -> bool:
        return self.failure is None

    @property
    def x(self) -> np.ndarray:
        return np.hstack([self.q, self.v])

    def to_frame(self, every: int = 1) -> pd.DataFrame:
        """Tidy DataFrame, one row per (decimated) sample, unit-suffixed columns."""
        sl = slice(None, None, every)
        cols: dict[str, np.ndarray] = {"t_s": self.t[sl]}
        for i in range(self.q.shape[1]):
            cols[f"q{i}_rad"] = self.q[sl, i]
        for i in range(self.v.shape[1]):
            cols[f"v{i}_radps"] = self.v[sl, i]
        for i in range(self.tau.shape[1]):
            cols[f"tau{i}_Nm"] = self.tau[sl, i]
        cols["cop_m"] = self.cop[sl]
        cols["f_normal_N"] = self.f_normal[sl]
        cols["f_tangent_N"] = self.f_tangent[sl]
        cols["com_x_m"] = self.com[sl, 0]
        cols["com_z_m"] = self.com[sl, 1]
        for k, val in self.info.items():
            cols[k] = val[sl]
        return pd.DataFrame(cols)


def _channels(model, disturbances, n_steps, dt):
    """Per-step force and impulse inputs, one channel per disturbance."""
    ds = [d for d in disturbances if d is not None]
    if not ds:
        ds = [Impulse(0.0)]
    n_ch = len(ds)
    W = np.zeros((model.nq, n_ch))
    at = np.zeros(n_ch)
    fx = np.zeros((n_ch, n_steps))
    p = np.zeros((n_ch, n_steps))
    for c, d in enumerate(ds):
        if not isinstance(d, (Impulse, Push)):
            raise ValueError(f"disturbance = {d!r} is not allowed: use lab.Impulse or lab.Push")
        W[model.check_link(d.link), c] = 1.0
        at[c] = d.at
        fx[c], p[c] = d.per_step(n_steps, dt)
    return W, at, fx, p


def _record_stride(n_steps: int, dt: float, record_dt: float, period_steps: int = 0) -> int:
    """Steps per recorded sample: the largest divisor of the trial (and of the control
    period) not above ``record_dt / dt``."""
    base = math.gcd(n_steps, period_steps) if period_steps else n_steps
    want = min(base, max(1, int(round(record_dt / dt))))  # no divisor of base exceeds it
    return max(d for d in range(1, want + 1) if base % d == 0)


def simulate(
    model,
    controller,
    disturbance=None,
    *,
    t_final: float = 5.0,
    dt: float = 1e-4,
    x0=None,
    criteria: FailureCriteria | None = None,
    record_dt: float = 1e-3,
    sensing: Sensing | None = None,
    actuation: Actuation | None = None,
    stop_on_failure: bool = False,
    latency: str | float = "ideal",
) -> Trajectory:
    """Simulate ``controller`` on ``model`` from ``x0`` (default upright rest) under
    ``disturbance`` (an :class:`Impulse`, a :class:`Push`, a list of them, or None).

    ``dt`` is the fixed RK4 step [s] and ``t_final`` the simulated time [s].  The
    trajectory is recorded every ``record_dt`` [s] (rounded to whole steps); failure
    detection still sees every step, through per-interval extremes of the CoP, the
    normal force and the friction ratio.

    ``sensing`` (noise, delay, finite-difference rates) and ``actuation`` (torque and
    rate limits, actuator lag, a control period for continuous controllers) make the
    trial imperfect (:mod:`lab.sim.imperfections`); left at None, or ideal, the trial runs
    exactly as without them.

    ``latency`` is the timing model (:func:`lab.sim.imperfections.check_latency`):
    ``"ideal"`` (the paper's setting, the default) applies each command at its own
    sample; ``"one_period"`` applies the command computed from the measurement at sample
    ``k`` from sample ``k + 1`` to ``k + 2``; a number is a fixed latency in seconds (a
    whole number of steps).  Until the first command arrives the actuators hold the
    static holding torque of the start state, ``N(q0, 0)`` of Eq. (1) (zero at upright
    rest).  A continuous controller with a latency is sampled at the actuation period
    (``Actuation.control_period_s``, default 1 ms) and its output delayed the same way:
    its measurement goes through a delay line of the latency (a continuous law has no
    solve to wait for, so the command of sample ``k`` is the law applied to the
    measurement of sample ``k``, acting one latency later).  The measured solve time of
    every sample stays in ``info``; ``meta`` records the latency and the budget it allows
    (:func:`lab.sim.imperfections.latency_budget_s`).

    ``stop_on_failure`` ends a sampled controller's trial at the control period in
    which it fails (the rest of the record is NaN: not simulated); a QP controller
    otherwise keeps solving for seconds after a fall.  Continuous controllers are one
    compiled rollout and always run to ``t_final``.
    """
    # as floats: a huge Python int (2**63) overflowed numpy's integer arithmetic
    t_final = check_positive("t_final", t_final)
    dt = check_positive("dt", dt)
    record_dt = check_positive("record_dt", record_dt)
    n_steps = t_final / dt
    if n_steps > MAX_STEPS:
        raise ValueError(
            f"t_final = {t_final!r} is not allowed with dt = {dt!r}: {n_steps:.3g} steps, at "
            f"most {MAX_STEPS:.0e}"
        )
    n_steps = int(round(n_steps))
    if n_steps < 1 or abs(n_steps * dt - t_final) > 1e-9 * max(1.0, t_final):
        raise ValueError(
            f"t_final = {t_final!r} is not allowed with dt = {dt!r}: t_final must be a whole "
            "number of steps"
        )
    if controller.model.nq != model.nq:
        raise ValueError(
            f"controller was built for a model with nq = {controller.model.nq}, "
            f"but the simulated model has nq = {model.nq}"
        )
    try:
        x0 = np.zeros(model.nx) if x0 is None else np.asarray(x0, dtype=float).ravel()
    except (TypeError, ValueError):
        raise ValueError(
            f"x0 = {x0!r} is not allowed: it must be {model.nx} finite numbers"
        ) from None
    if x0.shape != (model.nx,) or not np.isfinite(x0).all():
        raise ValueError(f"x0 = {x0!r} is not allowed: it must be {model.nx} finite numbers")
    criteria = criteria or FailureCriteria()
    dists = disturbance if isinstance(disturbance, (list, tuple)) else [disturbance]
    W, at, fx, p = _channels(model, dists, n_steps, dt)
    n_ch = W.shape[1]

    kind = getattr(controller, "kind", None)
    if kind not in ("continuous", "sampled"):
        raise ValueError(
            f"controller = {controller!r} is not allowed: its kind must be 'continuous' or "
            "'sampled' (see controllers.base)"
        )
    sensing = sensing or Sensing()
    actuation = actuation or Actuation()
    latency = check_latency(latency)
    given_sensing = sensing
    period, lat_s, sensing, lag = _timing(model, controller, x0, dt, latency, sensing, actuation)
    if not (sensing.ideal and actuation.ideal):
        X, tau, mon, info, k = _run_imperfect(
            model,
            controller,
            x0,
            fx,
            p,
            W,
            at,
            dt,
            record_dt,
            sensing,
            actuation,
            lag,
            criteria if stop_on_failure else None,
        )
        cop, f_n, f_t, com = info.pop("_cop"), info.pop("_fn"), info.pop("_ft"), info.pop("_com")
    elif kind == "continuous":
        k = _record_stride(n_steps, dt, record_dt)
        n_rec = n_steps // k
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
        out = outputs(X, _at_records(fx, k), W, at)
        tau = np.array(out[0]).T
        info = {k_: np.array(o).ravel() for k_, o in zip(info_names, out[5:])}
        cop, f_n, f_t = (np.array(o).ravel() for o in out[1:4])
        com = np.array(out[4]).T
    elif kind == "sampled":
        check_positive("period_s", controller.period_s)
        n_sub = int(round(controller.period_s / dt))
        if n_sub < 1 or not math.isclose(n_sub * dt, controller.period_s, rel_tol=1e-9):
            raise ValueError(
                f"period_s = {controller.period_s!r} is not allowed with dt = {dt!r}: the "
                "control period must be a whole number of simulation steps"
            )
        k_fine = _record_stride(n_steps, dt, record_dt, _piece_steps(n_sub, lag))
        stop = criteria if stop_on_failure else None
        X, tau, mon, info = _run_sampled(
            model, controller, x0, fx, p, W, at, n_sub, k_fine, dt, lag, stop
        )
        k = _record_stride(n_steps, dt, record_dt)
        if k % k_fine:
            k = k_fine
        X, tau, mon, info = _decimate(X, tau, mon, info, k // k_fine)
        n_rec = n_steps // k
        _, _, out_fn = rollout.plant(model, dt, n_ch)
        outputs = rollout.mapped(out_fn, n_rec + 1, model, ("pout", dt, n_ch))
        cop, f_n, f_t, com = outputs(X, tau.T, _at_records(fx, k), W, at)
        cop, f_n, f_t = (np.array(o).ravel() for o in (cop, f_n, f_t))
        com = np.array(com).T

    t = np.arange(X.shape[1]) * (k * dt)
    nq = model.nq
    q, v = X[:nq].T, X[nq : 2 * nq].T
    monitor = dict(zip(rollout.MONITOR_NAMES, mon))
    failure, t_fail, detail = criteria.evaluate(t, q, v, monitor)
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
            "t_final": t_final,
            "record_dt": k * dt,
            "sensing": asdict(given_sensing),
            "actuation": asdict(actuation),
            "latency": latency,
            "latency_s": lat_s,
            "control_period_s": period,
            "budget_s": latency_budget_s(latency, period) if period else None,
        },
    )


def _timing(model, controller, x0, dt, latency, sensing, actuation):
    """The control period, the latency [s], the sensing and the command queue's
    ``lag = (delay in periods, remainder in steps, holding torque)`` of a trial.
    A continuous controller's latency goes into its measurement's delay line."""
    kind = controller.kind
    if kind == "sampled":
        period = controller.period_s
    elif latency != "ideal" or not (sensing.ideal and actuation.ideal):
        period = actuation.control_period_s or 1e-3
    else:
        period = None  # an ideal continuous trial has no control period
    lat_s = latency_seconds(latency, period or 0.0)
    lag = (0, 0, None)
    if not lat_s:
        return period, lat_s, sensing, lag
    lat_steps = int(round(lat_s / dt))
    if not math.isclose(lat_steps * dt, lat_s, rel_tol=1e-9):
        raise ValueError(
            f"latency = {latency!r} is not allowed with dt = {dt!r}: it must be a whole "
            "number of simulation steps"
        )
    if kind == "continuous":
        n_per = lat_s / period
        if abs(n_per - round(n_per)) > 1e-9:
            raise ValueError(
                f"latency = {latency!r} is not allowed for a continuous controller sampled "
                f"at {period!r} s: it must be a whole number of control periods"
            )
        return period, lat_s, replace(sensing, delay_s=sensing.delay_s + lat_s), lag
    n_sub = max(int(round(period / dt)), 1)
    hold = model.bias(x0[: model.nq], np.zeros(model.nq))  # N(q0, 0) of Eq. (1)
    return period, lat_s, sensing, (lat_steps // n_sub, lat_steps % n_sub, hold)


def _piece_steps(n_sub: int, lag) -> int:
    """Steps between the instants the held command may change: the period, or with a
    latency that is not a whole number of periods, the gcd of the period and the rest."""
    return math.gcd(n_sub, lag[1]) if lag[1] else n_sub


def _decimate(X, tau, mon, info, r: int):
    """Keep every r-th record; monitors reduce over each group of r intervals."""
    if r == 1:
        return X, tau, mon, info
    groups = mon.reshape(mon.shape[0], -1, r)
    # the order of rollout.MONITOR_NAMES; fmin/fmax skip the NaN of the intervals not
    # simulated after an early stop inside a group (equal to min/max on every other
    # group), so the failure that stopped the trial is the one reported
    reduce = [np.fmin, np.fmax, np.fmin, np.fmax]
    mon = np.vstack([f.reduce(g, axis=1) for f, g in zip(reduce, groups)])
    return X[:, ::r], tau[::r], mon, {k: val[::r] for k, val in info.items()}


def _at_records(fx: np.ndarray, k: int) -> np.ndarray:
    """The force acting from each recorded sample on (the last one holds)."""
    rec = fx[:, ::k]
    return np.hstack([rec, rec[:, -1:]])


def _failed(criteria, X, mon, nq, r0, r1, k, dt) -> bool:
    """Has the trial failed within records ``r0..r1`` (for ``stop_on_failure``)?"""
    if criteria is None:
        return False
    t = np.arange(r0, r1 + 1) * k * dt
    seg = dict(zip(rollout.MONITOR_NAMES, mon[:, r0:r1]))
    q, v = X[:nq, r0 : r1 + 1].T, X[nq : 2 * nq, r0 : r1 + 1].T
    return criteria.evaluate(t, q, v, seg, check_rest=False)[0] is not None


def _run_sampled(model, controller, x0, fx, p, W, at, n_sub, k, dt, lag, stop=None):
    """Zero-order hold: call ``control`` every period, roll the plant in between
    (:func:`_sample_loop`).  ``stop``: the failure criteria that end the trial early,
    or None."""
    n_ch = W.shape[1]
    n_steps = fx.shape[1]
    chunk = rollout.plant_chunk(model, dt, n_ch, k)
    _, jump, _ = rollout.plant(model, dt, n_ch)
    controller.reset(x0)

    def roll(x, y, u, a, b, p_):
        fn = rollout.mapped_accum(chunk, (b - a) // k, model, ("pchunk", dt, n_ch, k))
        return fn(x, u, fx[:, a:b], p_[:, a:b], W, at)

    X, _, U, mon, infos, stopped = _sample_loop(
        x0,
        n_steps,
        n_sub,
        k,
        model.nx,
        model.nu,
        p,
        lambda x, pk: jump(x, pk, W, at),
        roll,
        lambda x: x,
        _commander(controller, dt),
        lag,
        _stopper(stop, model.nq, k, dt),
    )
    tau = U.T.copy()
    if stopped is not None:  # after a stop: the rest of the record is not simulated
        tau[stopped:] = np.nan
    n_rec = n_steps // k
    keys = sorted({key for d in infos for key in d})
    per_sample = {key: np.array([d.get(key, np.nan) for d in infos], dtype=float) for key in keys}
    # Hold each sample's info over its period, so info arrays align with t.
    idx = np.minimum(np.arange(n_rec + 1) * k // n_sub, len(infos) - 1)
    info = {key: val[idx] for key, val in per_sample.items()}
    return X, tau, mon, info


def _commander(controller, dt):
    """``command(k0, y) -> (u, info)`` of a sampled controller at step ``k0``."""

    def command(k0, y):
        cmd = controller.control(k0 * dt, y)
        return np.asarray(cmd.u, dtype=float).ravel(), dict(cmd.info)

    return command


def _stopper(criteria, nq, k, dt):
    """``stop(X, mon, r0, r1)`` for ``stop_on_failure``, or None."""
    if criteria is None:
        return None
    return lambda X, mon, r0, r1: _failed(criteria, X, mon, nq, r0, r1, k, dt)


def _sample_loop(xs, n_steps, n_sub, k, nx, nu, p, jump, roll, observe, command, lag, stop):
    """The one loop over control samples, for every path that calls a controller from
    Python (ideal sampled, imperfect sampled, imperfect continuous without the compiled
    rollout).

    At each sample ``k0`` an impulse landing there is applied at once, ``observe(x)``
    gives what the controller sees, ``command(t, y)`` returns ``(u, info)`` (``info``
    None: a continuous controller, nothing to record), and ``roll(xs, y, u, k0, k1)``
    rolls the plant over steps ``k0..k1`` with ``u`` held, returning the records and
    the monitor.  ``lag = (delay, offset, hold)`` is the latency in whole periods plus
    a remainder in steps: the command of sample ``j`` acts from step
    ``k0_j + delay * n_sub + offset`` for one period; before the first command the
    actuators hold ``hold``.  ``stop(X, mon, r0, r1)`` says the trial has failed.

    Returns ``(X, Y, U, mon, infos, stopped)``; ``stopped`` is the last simulated
    record after an early stop, else None (the rest of ``X`` and ``mon`` is NaN)."""
    delay, offset, hold = lag
    n_rec = n_steps // k
    X = np.empty((len(xs), n_rec + 1))
    Y = np.empty((nx, n_rec + 1))
    U = np.zeros((nu, n_rec + 1))
    mon = np.empty((len(rollout.MONITOR_NAMES), n_rec))
    X[:, 0] = xs
    infos: list[dict] = []
    queue = [hold] * (delay + (1 if offset else 0))  # computed, not yet acting
    p = p.copy()
    stopped = None
    for k0 in range(0, n_steps, n_sub):
        if p[:, k0].any():  # an impulse landing on a sample instant is seen at once
            xs = xs.copy()
            xs[:nx] = np.array(jump(xs[:nx], p[:, k0])).ravel()
            X[:, k0 // k] = xs
            p[:, k0] = 0.0
        y = observe(xs[:nx])
        u, info = command(k0, y)
        if info is not None:
            infos.append(info)
        queue.append(u)
        k1 = min(k0 + n_sub, n_steps)
        # with an offset the period has two pieces: the older command, then the newer
        pieces = [(k0, min(k0 + offset, k1), queue.pop(0))] if offset else []
        pieces.append((pieces[0][1] if offset else k0, k1, queue[0] if offset else queue.pop(0)))
        for a, b, u_now in pieces:
            if b == a:
                continue
            ra, rb = a // k, b // k
            seg, m = roll(xs, y, u_now, a, b, p)
            seg = np.array(seg)
            X[:, ra + 1 : rb + 1] = seg
            Y[:, ra : rb + 1] = y[:, None]
            U[:, ra : rb + 1] = u_now[:, None]
            mon[:, ra:rb] = np.array(m)
            xs = seg[:, -1]
        r0, r1 = k0 // k, k1 // k
        if stop is not None and stop(X, mon, r0, r1):
            X[:, r1 + 1 :] = np.nan
            Y[:, r1 + 1 :] = np.nan
            mon[:, r1:] = np.nan
            stopped = r1
            break
    return X, Y, U, mon, infos, stopped


# Continuous controllers under imperfect sensing run as one compiled rollout over the
# control samples (lab.sim.rollout.measured_samples), about 7x faster than the Python
# loop below; False runs the same trial through that loop, which the tests use as
# an independent second implementation.
COMPILED_MEASUREMENT = True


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


def _run_imperfect(
    model, controller, x0, fx, p, W, at, dt, record_dt, sensing, actuation, lag, stop=None
):
    """Sampled measurement, imperfect sensing and actuation (:mod:`lab.sim.imperfections`).

    Every control period the controller sees ``Measurement.observe(x)``; continuous
    controllers keep integrating their own state with the plant, the measurement held.
    Returns ``(X, tau, monitor, info, k)`` on the common record.
    """
    continuous = controller.kind == "continuous"
    if continuous:
        period = actuation.control_period_s or 1e-3
    else:  # a sampled controller keeps its own period (control_period_s is for the others)
        period = controller.period_s
    n_sub = int(round(period / dt))
    if n_sub < 1 or not math.isclose(n_sub * dt, period, rel_tol=1e-9):
        raise ValueError(
            f"control period {period!r} s is not allowed with dt = {dt!r}: it must be a "
            "whole number of simulation steps"
        )
    n_steps, n_ch = fx.shape[1], W.shape[1]
    limits = actuation.limits(model.nu)
    lagged = actuation.lag_s > 0
    s = _Imperfect(
        model=model,
        controller=controller,
        continuous=continuous,
        x0=x0,
        fx=fx,
        p=p,
        W=W,
        at=at,
        dt=dt,
        n_sub=n_sub,
        k=_record_stride(n_steps, dt, record_dt, _piece_steps(n_sub, lag)),
        act=np.concatenate([*limits, [1.0 / actuation.lag_s if lagged else 0.0]]),
        lagged=lagged,
        meas=Measurement(sensing, model.nq, period, x_before=x0),
        owner=rollout.owner(controller, model) if continuous else model,
        key=("measured", dt, n_ch, lagged),
    )
    if continuous and COMPILED_MEASUREMENT and n_steps % n_sub == 0:
        X, Y, U, mon, infos = _imperfect_compiled(s)
    else:
        X, Y, U, mon, infos = _imperfect_loop(s, stop, lag)
    return _imperfect_outputs(s, X, Y, U, mon, infos, record_dt)


def _imperfect_loop(s: _Imperfect, stop, lag):
    """The Python loop over control samples (any controller), :func:`_sample_loop`
    on the measured rollout."""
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
        command = _commander(s.controller, s.dt)

    def roll(x, y, u, a, b, p_):
        fn = rollout.mapped_accum(chunk, (b - a) // s.k, s.owner, ("mchunk", s.key, s.k))
        return fn(x, y, u, s.act, s.fx[:, a:b], p_[:, a:b], s.W, s.at)

    X, Y, U, mon, infos, _ = _sample_loop(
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
        lag,
        None if s.continuous else _stopper(stop, m.nq, s.k, s.dt),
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
    out = outputs(X, Y, U, s.act, _at_records(s.fx, s.k), s.W, s.at)
    info = {name: np.array(o).ravel() for name, o in zip(info_names, out[5:])}
    if infos:  # a sampled controller's info, held over each period
        idx = np.minimum(np.arange(n_rec + 1) * s.k // s.n_sub, len(infos) - 1)
        for key in sorted({key for d in infos for key in d}):
            info[key] = np.array([d.get(key, np.nan) for d in infos], dtype=float)[idx]
    for i in range(m.nx):
        info[f"y{i}"] = Y[i]
    info["_cop"], info["_fn"], info["_ft"] = (np.array(o).ravel() for o in out[1:4])
    info["_com"] = np.array(out[4]).T
    tau = np.array(out[0]).T
    k_out = _record_stride(s.n_steps, s.dt, record_dt)
    r = k_out // s.k if k_out % s.k == 0 else 1
    X, tau, mon, info = _decimate(X, tau, mon, info, r)
    return X, tau, mon, info, s.k * r
