"""Per-trajectory metrics: the numbers a study table reports for one trial.

Every metric is a plain float (or bool / str) with its unit in its name, so that a
row of metrics is JSON and a column of a tidy table.  A metric that does not apply
is NaN (``solve_us_*`` for a continuous controller, ``settle_time_s`` for a trial
that never settles).

For a failed trial, peaks, effort and solver statistics are taken **up to the
failure** (the recorded sample at ``failure_time_s`` included): after the foot
rotates or the model falls, the flat-foot model no longer describes the robot, and
the simulated motion beyond that point (a CoP of hundreds of metres as the normal
force vanishes) says nothing about the controller.
"""

from __future__ import annotations

import math

import numpy as np

from lab.core.failure import FailureCriteria


def _f(x) -> float:
    x = float(x)
    return x if math.isfinite(x) else math.nan


def peak_abs(a: np.ndarray) -> float:
    """max |a|, NaN if ``a`` is empty or holds a non-finite value."""
    a = np.asarray(a, dtype=float)
    if a.size == 0 or not np.isfinite(a).all():
        return math.nan
    return float(np.abs(a).max())


def settle_time(t, q, v, angle_rad: float, rate_rads: float) -> float:
    """[s] the earliest time from which every angle stays within ``angle_rad`` and
    every rate within ``rate_rads`` of upright rest until the end; NaN if the last
    sample is not at rest."""
    t, q, v = np.asarray(t), np.asarray(q), np.asarray(v)
    inside = (np.abs(q) <= angle_rad).all(axis=1) & (np.abs(v) <= rate_rads).all(axis=1)
    if inside.size == 0 or not inside[-1]:
        return math.nan
    outside = np.flatnonzero(~inside)
    return float(t[0]) if outside.size == 0 else float(t[outside[-1] + 1])


def torque_rate_peaks(t, tau, period_s: float | None = None) -> np.ndarray:
    """[N m/s] per joint: peak |d tau / dt|.

    For a continuous controller, finite differences of the recorded torque.  For a
    sampled controller (zero-order hold, ``period_s`` given) the torque is a
    staircase; its rate is taken as the jump between consecutive control samples
    over the control period."""
    t, tau = np.asarray(t, dtype=float), np.asarray(tau, dtype=float)
    if len(t) < 2:
        return np.full(tau.shape[1], math.nan)
    if period_s:
        rec = t[1] - t[0]
        stride = max(1, int(round(period_s / rec)))
        samples = tau[::stride]
        if len(samples) < 2:
            return np.full(tau.shape[1], math.nan)
        rate = np.diff(samples, axis=0) / period_s
    else:
        rate = np.diff(tau, axis=0) / np.diff(t)[:, None]
    return np.array([peak_abs(rate[:, i]) for i in range(tau.shape[1])])


def trajectory_metrics(
    traj, criteria: FailureCriteria | None = None, period_s: float | None = None
) -> dict:
    """The row of metrics of one :class:`lab.Trajectory`.

    ``criteria`` supplies the rest thresholds of ``settle_time_s``; ``period_s`` is
    the control period of a sampled controller (see :func:`torque_rate_peaks`)."""
    criteria = criteria or FailureCriteria()
    t, q, v, tau = traj.t, traj.q, traj.v, traj.tau
    mon = traj.monitor or {}
    cop, f_normal, info = traj.cop, traj.f_normal, traj.info
    if traj.failure_time is not None:
        n = int(np.searchsorted(t, traj.failure_time, side="right"))  # samples up to it
        t, q, v, tau, cop, f_normal = (a[:n] for a in (t, q, v, tau, cop, f_normal))
        mon = {k: a[:n] for k, a in mon.items()}
        info = {k: a[:n] for k, a in info.items()}
    if "cop_min" in mon and "cop_max" in mon:
        # Per-step extremes: the simulator checks every step, so the peak does too.
        max_cop = peak_abs(np.concatenate([mon["cop_min"], mon["cop_max"]]))
    else:
        max_cop = peak_abs(cop)
    min_normal = _f(np.min(mon["f_normal_min"])) if "f_normal_min" in mon else _f(np.min(f_normal))
    out: dict = {
        "survived": bool(traj.recovered),
        "failure": traj.failure or "",
        "failure_time_s": _f(traj.failure_time) if traj.failure_time is not None else math.nan,
        "failure_detail": traj.failure_detail or "",
        "max_cop_m": max_cop,
        "min_normal_N": min_normal,
    }
    nq = q.shape[1]
    for i in range(nq):
        out[f"max_q{i}_rad"] = peak_abs(q[:, i])
    for i in range(nq):
        out[f"max_tau{i}_Nm"] = peak_abs(tau[:, i])
    for i, r in enumerate(torque_rate_peaks(t, tau, period_s)):
        out[f"max_dtau{i}_Nmps"] = _f(r)
    out["settle_time_s"] = (
        settle_time(t, q, v, criteria.rest_angle_rad, criteria.rest_rate_rads)
        if traj.failure is None
        else math.nan
    )
    # Control effort: integral of sum_i tau_i^2 over the trial (trapezoid) [N^2 m^2 s].
    sq = (np.asarray(tau, dtype=float) ** 2).sum(axis=1)
    out["effort_N2m2s"] = _f(np.sum(0.5 * (sq[1:] + sq[:-1]) * np.diff(t))) if len(t) > 1 else 0.0
    out.update(solver_stats(info, t, period_s, whole=len(t) == len(traj.t)))
    meta = getattr(traj, "meta", None) or {}  # a duck-typed trajectory may have none
    out.update(realtime_stats(info, t, meta, period_s, whole=len(t) == len(traj.t)))
    return out


def _per_sample(info: dict, t, period_s, whole: bool, key: str) -> np.ndarray:
    """One value of ``info[key]`` per control sample (the simulator holds each sample's
    info over its period; the last record, at t_final, repeats the last sample)."""
    a = np.asarray(info[key], dtype=float)
    if period_s and len(t) > 1:
        stride = max(1, int(round(period_s / (t[1] - t[0]))))
        return a[slice(0, len(a) - 1 if whole and len(a) > 1 else len(a), stride)]
    return a


def realtime_stats(info: dict, t, meta: dict, period_s: float | None, whole: bool = True) -> dict:
    """Did the controller keep real time on the machine that ran the trial?

    * ``period_us`` [us]: the control period (declared: a sampled controller's own, or
      the actuation period at which a continuous one is sampled; NaN for an ideal
      continuous trial, which has none);
    * ``solve_us_p99`` [us]: the 99th percentile of the measured per-sample solve time;
    * ``overruns``: samples whose measured solve took longer than the budget the
      declared latency allows (``meta["budget_s"]``, see
      :func:`lab.sim.imperfections.latency_budget_s`);
    * ``realtime``: no overrun.

    The solve time is ``info["solve_us"]``, or for a controller that reports only its
    plans' times, ``info["solve_s"]`` over the samples that planned (``nmpc``: the
    NLP; its tracking law's microseconds between plans are not measured).  A controller
    that reports neither (a continuous law, compiled into the rollout) has NaN
    ``solve_us_p99`` and ``overruns`` and an empty
    ``realtime``: not measured, so not claimed.  Measured columns: they differ from run
    to run (:data:`lab.engine.table.TIMING_COLUMNS`)."""
    control_period = meta.get("control_period_s")
    out = {
        "solve_us_p99": math.nan,
        "period_us": math.nan if not control_period else float(control_period) * 1e6,
        "overruns": math.nan,
        "realtime": "",
    }
    if "solve_us" in info:
        us = _per_sample(info, t, period_s, whole, "solve_us")
    elif "solve_s" in info:  # the samples that planned
        us = _per_sample(info, t, period_s, whole, "solve_s") * 1e6
        us = us[us > 0]
    else:
        return out
    us = us[np.isfinite(us)]
    if us.size:
        out["solve_us_p99"] = float(np.percentile(us, 99))
    budget = meta.get("budget_s")
    if budget:
        n_over = int(np.sum(us > float(budget) * 1e6))
        out["overruns"] = float(n_over)
        out["realtime"] = "yes" if n_over == 0 else "no"
    return out


def solver_stats(info: dict, t, period_s: float | None, whole: bool = True) -> dict:
    """``solve_us_p50/p95/max`` over the control samples, and the counts of samples
    whose solve failed (``solver_fail_count``) or fell back (``fallback_count``).
    NaN where the controller reports no solve time.

    The simulator holds each sample's info over its period, and the last record
    (at t_final) repeats the last sample: ``whole`` says the arrays end there."""
    out = {
        "solve_us_p50": math.nan,
        "solve_us_p95": math.nan,
        "solve_us_max": math.nan,
        "solver_fail_count": math.nan,
        "fallback_count": math.nan,
    }
    if "solve_us" not in info:
        return out
    us = np.asarray(info["solve_us"], dtype=float)
    if period_s and len(t) > 1:
        stride = max(1, int(round(period_s / (t[1] - t[0]))))
        pick = slice(0, len(us) - 1 if whole and len(us) > 1 else len(us), stride)
    else:
        pick = slice(None)
    us = us[pick]
    us = us[np.isfinite(us)]
    if us.size:
        out["solve_us_p50"] = float(np.percentile(us, 50))
        out["solve_us_p95"] = float(np.percentile(us, 95))
        out["solve_us_max"] = float(us.max())
    if "solver_ok" in info:
        ok = np.asarray(info["solver_ok"], dtype=float)[pick]
        out["solver_fail_count"] = float(np.sum(ok == 0))
    if "fallback" in info:
        fb = np.asarray(info["fallback"], dtype=float)[pick]
        out["fallback_count"] = float(np.sum(fb != 0))
    return out
