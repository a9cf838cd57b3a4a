"""The sampled control loop, engine-neutral: what every engine that calls a controller
from Python shares.

An engine supplies only its physics, as two callbacks of :func:`sample_loop`:
``jump(x, p_k)`` applies the impulses landing on a step, ``roll(xs, y, u, a, b, p)``
advances steps ``a..b`` with the torque ``u`` held and returns the records and the
per-interval monitor (the rows of :data:`lab.sim.rollout.MONITOR_NAMES`).  The rest is
here, written once: the timing model of a trial (:func:`timing`: control period,
latency, :class:`LatencyQueue`), the controller call (:func:`commander`), the record
stride (:func:`record_stride`), the per-sample info held over its period
(:func:`hold_info`), the early stop (:func:`stopper`) and the decimation of records
and monitors (:func:`decimate`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from lab.core.params import check_positive
from lab.sim.imperfections import Sensing, latency_seconds
from lab.sim.rollout import MONITOR_NAMES


@dataclass(frozen=True, eq=False)
class LatencyQueue:
    """The commands a latency delays: the command computed at sample ``j`` (step
    ``k0_j``) acts from step ``k0_j + delay * n_sub + offset`` for one period.

    * ``delay``: the latency's whole control periods;
    * ``offset``: its remainder, in simulation steps;
    * ``hold``: the torque acting before the first command arrives (None: no latency).
    """

    delay: int = 0
    offset: int = 0
    hold: np.ndarray | None = None

    def piece_steps(self, n_sub: int) -> int:
        """Steps between the instants the held command may change: the period, or with
        an offset, the gcd of the period and the offset."""
        return math.gcd(n_sub, self.offset) if self.offset else n_sub


@dataclass(frozen=True, eq=False)
class Timing:
    """The timing model of a trial (:func:`timing`).

    * ``period_s``: the control period [s]; None for an ideal continuous trial;
    * ``n_sub``: simulation steps per control period (0 without a period);
    * ``latency_s``: the latency [s];
    * ``sensing``: the sensing the controller gets (a continuous controller's latency
      is added to its measurement's delay line);
    * ``queue``: the command queue of a sampled controller's latency.
    """

    period_s: float | None
    n_sub: int
    latency_s: float
    sensing: Sensing
    queue: LatencyQueue


def control_steps(period_s: float, dt: float, name: str = "period_s") -> int:
    """Simulation steps per control period, or a ``ValueError`` naming ``name`` if
    ``period_s`` is not a whole number (at least one) of steps of ``dt``."""
    n_sub = int(round(period_s / dt))
    if n_sub < 1 or not math.isclose(n_sub * dt, period_s, rel_tol=1e-9):
        raise ValueError(
            f"{name} = {period_s!r} is not allowed with dt = {dt!r}: the control period "
            "must be a whole number of simulation steps"
        )
    return n_sub


def timing(model, controller, x0, dt, latency, sensing, actuation) -> Timing:
    """The control period, latency and command queue of a trial, checked.

    A sampled controller keeps its ``period_s``; a continuous one is sampled at
    ``actuation.control_period_s`` (default 1 ms) once a latency or an imperfection is
    present, else it has no period.  ``latency`` (already checked by
    :func:`lab.sim.imperfections.check_latency`) must be a whole number of steps; for a
    continuous controller a whole number of periods, and it goes into the delay line of
    its measurement (a continuous law has no solve to wait for).  A sampled controller's
    latency goes into the :class:`LatencyQueue`, whose ``hold`` is the static holding
    torque of the start state, ``N(q0, 0)`` of Eq. (1)."""
    name = "period_s"
    if controller.kind == "sampled":
        period = controller.period_s
        check_positive("period_s", period)
    elif latency != "ideal" or not (sensing.ideal and actuation.ideal):
        period, name = actuation.control_period_s or 1e-3, "control_period_s"
    else:
        period = None  # an ideal continuous trial has no control period
    n_sub = control_steps(period, dt, name) if period else 0
    lat_s = latency_seconds(latency, period or 0.0)
    if not lat_s:
        return Timing(period, n_sub, lat_s, sensing, LatencyQueue())
    lat_steps = int(round(lat_s / dt))
    if not math.isclose(lat_steps * dt, lat_s, rel_tol=1e-9):
        raise ValueError(
            f"latency = {latency!r} is not allowed with dt = {dt!r}: it must be a whole "
            "number of simulation steps"
        )
    if controller.kind == "continuous":
        n_per = lat_s / period
        if abs(n_per - round(n_per)) > 1e-9:
            raise ValueError(
                f"latency = {latency!r} is not allowed for a continuous controller sampled "
                f"at {period!r} s: it must be a whole number of control periods"
            )
        delayed = replace(sensing, delay_s=sensing.delay_s + lat_s)
        return Timing(period, n_sub, lat_s, delayed, LatencyQueue())
    # N(q0, 0) of Eq. (1); a model without the chain's bias (a floating-base robot,
    # whose engine refuses a latency) holds nothing
    bias = getattr(model, "bias", None)
    hold = bias(x0[: model.nq], np.zeros(model.nq)) if bias else np.zeros(model.nu)
    queue = LatencyQueue(lat_steps // n_sub, lat_steps % n_sub, hold)
    return Timing(period, n_sub, lat_s, sensing, queue)


def record_stride(n_steps: int, dt: float, record_dt: float, period_steps: int = 0) -> int:
    """Steps per recorded sample: the largest divisor of the trial (and of the control
    period) not above ``record_dt / dt``."""
    base = math.gcd(n_steps, period_steps) if period_steps else n_steps
    want = min(base, max(1, int(round(record_dt / dt))))  # no divisor of base exceeds it
    return max(d for d in range(1, want + 1) if base % d == 0)


def commander(controller, dt: float):
    """``command(k0, y) -> (u, info)``: a sampled controller's ``control`` at step ``k0``."""

    def command(k0, y):
        cmd = controller.control(k0 * dt, y)
        return np.asarray(cmd.u, dtype=float).ravel(), dict(cmd.info)

    return command


def hold_info(infos: list[dict], n_rec: int, k: int, n_sub: int) -> dict[str, np.ndarray]:
    """Each sample's ``info`` held over its period, on the ``n_rec + 1`` records of
    stride ``k``: one array per key (sorted), NaN where a sample lacks the key."""
    keys = sorted({key for d in infos for key in d})
    idx = np.minimum(np.arange(n_rec + 1) * k // n_sub, len(infos) - 1)
    return {
        key: np.array([d.get(key, np.nan) for d in infos], dtype=float)[idx] for key in keys
    }


def stopper(criteria, nq: int, k: int, dt: float):
    """``stop(X, mon, r0, r1)``: has the trial failed within records ``r0..r1`` (by
    ``criteria``, the rest check aside)?  None when ``criteria`` is None."""
    if criteria is None:
        return None

    def stop(X, mon, r0, r1):
        t = np.arange(r0, r1 + 1) * k * dt
        seg = dict(zip(MONITOR_NAMES, mon[:, r0:r1]))
        q, v = X[:nq, r0 : r1 + 1].T, X[nq : 2 * nq, r0 : r1 + 1].T
        return criteria.evaluate(t, q, v, seg, check_rest=False)[0] is not None

    return stop


def decimate(X, tau, mon, info, r: int):
    """Keep every r-th record; monitors reduce over each group of r intervals."""
    if r == 1:
        return X, tau, mon, info
    groups = mon.reshape(mon.shape[0], -1, r)
    # the order of MONITOR_NAMES; fmin/fmax skip the NaN of the intervals not
    # simulated after an early stop inside a group (equal to min/max on every other
    # group), so the failure that stopped the trial is the one reported
    reduce = [np.fmin, np.fmax, np.fmin, np.fmax]
    mon = np.vstack([f.reduce(g, axis=1) for f, g in zip(reduce, groups)])
    return X[:, ::r], tau[::r], mon, {k: val[::r] for k, val in info.items()}


def sample_loop(xs, n_steps, n_sub, k, nx, nu, p, jump, roll, observe, command, queue, stop):
    """The one loop over control samples, for every path that calls a controller from
    Python.

    ``xs`` is the start of the rolled state (the plant's ``nx`` first, then any state
    the engine carries); ``p`` the per-step impulses (one row per channel).  At each
    sample ``k0`` an impulse landing there is applied at once (``jump(x, p[:, k0])``),
    ``observe(x)`` gives what the controller sees, ``command(k0, y)`` returns
    ``(u, info)`` (``info`` None: nothing to record), and ``roll(xs, y, u, a, b, p)``
    rolls steps ``a..b`` with ``u`` held, returning the ``(b - a) / k`` records and the
    monitor.  ``queue`` (:class:`LatencyQueue`) delays the commands; ``stop(X, mon,
    r0, r1)`` (or None) says the trial has failed.

    Returns ``(X, Y, U, mon, infos, stopped)``; ``stopped`` is the last simulated
    record after an early stop, else None (the rest of ``X`` and ``mon`` is NaN)."""
    delay, offset, hold = queue.delay, queue.offset, queue.hold
    n_rec = n_steps // k
    X = np.empty((len(xs), n_rec + 1))
    Y = np.empty((nx, n_rec + 1))
    U = np.zeros((nu, n_rec + 1))
    mon = np.empty((len(MONITOR_NAMES), n_rec))
    X[:, 0] = xs
    infos: list[dict] = []
    pending = [hold] * (delay + (1 if offset else 0))  # computed, not yet acting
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
        pending.append(u)
        k1 = min(k0 + n_sub, n_steps)
        # with an offset the period has two pieces: the older command, then the newer
        pieces = [(k0, min(k0 + offset, k1), pending.pop(0))] if offset else []
        pieces.append(
            (pieces[0][1] if offset else k0, k1, pending[0] if offset else pending.pop(0))
        )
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
