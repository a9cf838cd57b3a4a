"""Tests of the per-trial metrics (lab.sim.metrics).

Oracles: synthetic trajectories whose peaks, settle time, torque rates and effort are
known by hand or in closed form, and one simulated trial whose metrics are recomputed
here from its arrays.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import controllers
import lab
from lab.sim.metrics import (
    peak_abs,
    realtime_stats,
    settle_time,
    solver_stats,
    torque_rate_peaks,
    trajectory_metrics,
)


def synthetic(t, q, v, tau, *, cop=None, f_normal=None, info=None, failure=None,
              failure_time=None, monitor=None, meta=None):  # fmt: skip
    """A two-joint :class:`lab.Trajectory` with the given arrays (others zero / m g)."""
    n = len(t)
    return lab.Trajectory(
        t=np.asarray(t, dtype=float),
        q=np.asarray(q, dtype=float),
        v=np.asarray(v, dtype=float),
        tau=np.asarray(tau, dtype=float),
        cop=np.zeros(n) if cop is None else np.asarray(cop, dtype=float),
        f_normal=np.full(n, 686.7) if f_normal is None else np.asarray(f_normal, dtype=float),
        f_tangent=np.zeros(n),
        com=np.zeros((n, 2)),
        info={} if info is None else info,
        failure=failure,
        failure_time=failure_time,
        monitor={} if monitor is None else monitor,
        meta={} if meta is None else meta,
    )


def test_peak_abs_is_the_largest_magnitude_or_nan():
    assert peak_abs([0.5, -2.0, 1.5]) == 2.0
    assert math.isnan(peak_abs([]))
    assert math.isnan(peak_abs([1.0, math.nan]))
    assert math.isnan(peak_abs([1.0, math.inf]))


def test_settle_time_of_an_exponential_decay():
    """q = 0.2 e^-t, v = -0.2 e^-t on a 1 ms grid: inside (0.05 rad, 0.1 rad/s) from
    t = ln 4 on (the angle is the later of the two), so the settle time is the
    first grid point at or after ln 4."""
    t = np.arange(0.0, 3.0 + 5e-4, 1e-3)
    e = 0.2 * np.exp(-t)
    q = np.column_stack([e, 0.5 * e])
    v = np.column_stack([-e, -0.5 * e])
    want = t[np.searchsorted(t, math.log(4.0) - 1e-12)]
    assert settle_time(t, q, v, 0.05, 0.1) == pytest.approx(want, abs=1e-12)  # grid rounding


def test_settle_time_counts_only_the_last_entry_into_rest():
    """A state that leaves rest again settles at its last entry; one never at rest at
    the end has no settle time; one always at rest settles at the start."""
    t = np.linspace(0.0, 1.0, 11)
    q = np.zeros((11, 2))
    v = np.zeros((11, 2))
    q[3, 0] = 0.2  # out at t = 0.3
    q[6, 1] = -0.2  # and again at t = 0.6
    assert settle_time(t, q, v, 0.05, 0.1) == pytest.approx(0.7)
    v[-1, 0] = 0.5
    assert math.isnan(settle_time(t, q, v, 0.05, 0.1))
    assert settle_time(t, np.zeros((11, 2)), np.zeros((11, 2)), 0.05, 0.1) == 0.0


def test_torque_rate_of_a_continuous_sine():
    """tau = A sin(w t): the peak rate is A w; forward differences on a grid of dt
    underestimate it by at most A w (w dt)^2 / 8 (the chord's slope at the peak)."""
    A, w, dt = 30.0, 2.0 * math.pi * 3.0, 1e-4
    t = np.arange(0.0, 1.0, dt)
    tau = np.column_stack([A * np.sin(w * t), -2 * A * np.sin(w * t)])
    got = torque_rate_peaks(t, tau)
    bound = A * w * (w * dt) ** 2 / 8
    assert got == pytest.approx([A * w, 2 * A * w], abs=2 * bound + 1e-9)


def test_torque_rate_of_a_sampled_staircase_is_the_largest_jump_per_period():
    """A zero-order hold of samples every 10 ms recorded at 1 ms: the rate is the
    largest jump between consecutive samples over the period, not the jump over one
    recorded step (which would be ten times larger)."""
    samples = np.array([[0.0, 1.0], [5.0, 1.0], [4.0, -2.0], [4.0, 6.0]])
    tau = np.repeat(samples, 10, axis=0)
    t = np.arange(len(tau)) * 1e-3
    got = torque_rate_peaks(t, tau, period_s=0.01)
    np.testing.assert_allclose(got, [5.0 / 0.01, 8.0 / 0.01], rtol=1e-12)  # rounding
    assert np.isnan(torque_rate_peaks(t[:1], tau[:1])).all()


def test_effort_is_the_integral_of_the_squared_torques():
    """tau = (c, a t): the integral of c^2 + a^2 t^2 over [0, T] is c^2 T + a^2 T^3 / 3;
    the trapezoid rule overestimates the second term by a^2 T dt^2 / 6 exactly."""
    c, a, T, dt = 3.0, 2.0, 2.0, 1e-3
    t = np.linspace(0.0, T, int(round(T / dt)) + 1)
    tau = np.column_stack([np.full_like(t, c), a * t])
    z = np.zeros((len(t), 2))
    m = trajectory_metrics(synthetic(t, z, z, tau))
    exact = c * c * T + a * a * T**3 / 3 + a * a * T * dt * dt / 6
    assert m["effort_N2m2s"] == pytest.approx(exact, rel=1e-12)  # rounding of the sum


def test_a_failed_trial_is_measured_up_to_the_failure_only():
    """After the failure the arrays hold nonsense (a CoP of metres, huge torques);
    peaks, effort and solver statistics stop at the sample at the failure time."""
    t = np.linspace(0.0, 1.0, 11)
    q = np.zeros((11, 2))
    q[:, 0] = np.linspace(0.0, 0.5, 11)
    q[6:, 0] = 3.0  # beyond the failure at t = 0.5
    tau = np.ones((11, 2))
    tau[6:] = 1e6
    cop = np.linspace(-0.05, 0.05, 11)
    cop[6:] = 40.0
    info = {"solve_us": np.r_[np.full(6, 10.0), np.full(5, 1e9)]}
    tr = synthetic(t, q, np.zeros((11, 2)), tau, cop=cop, info=info, failure="fall",
                   failure_time=0.5, meta={})  # fmt: skip
    m = trajectory_metrics(tr)
    assert (m["survived"], m["failure"], m["failure_time_s"]) == (False, "fall", 0.5)
    assert m["max_q0_rad"] == pytest.approx(0.25)  # the sample at t = 0.5 included
    assert m["max_tau0_Nm"] == 1.0 and m["max_cop_m"] == pytest.approx(0.05)
    assert m["effort_N2m2s"] == pytest.approx(2 * 0.5)  # (1 + 1) N^2 m^2 over 0.5 s
    assert m["solve_us_max"] == 10.0
    assert math.isnan(m["settle_time_s"])  # a failed trial never settles


def test_the_per_step_monitor_decides_the_cop_and_normal_force_peaks():
    """Between recorded samples the simulator keeps every step's extremes: those,
    not the recorded samples, give max_cop_m and min_normal_N."""
    t = np.linspace(0.0, 0.3, 4)
    z = np.zeros((4, 2))
    monitor = {
        "cop_min": np.array([-0.01, -0.093, -0.02]),
        "cop_max": np.array([0.02, 0.01, 0.071]),
        "f_normal_min": np.array([600.0, 512.5, 640.0]),
    }
    m = trajectory_metrics(synthetic(t, z, z, z, cop=np.full(4, 0.01), monitor=monitor))
    assert m["max_cop_m"] == 0.093 and m["min_normal_N"] == 512.5
    m = trajectory_metrics(synthetic(t, z, z, z, cop=[0.0, -0.03, 0.02, 0.0],
                                     f_normal=[700.0, 650.0, 690.0, 700.0]))  # fmt: skip
    assert m["max_cop_m"] == 0.03 and m["min_normal_N"] == 650.0


def _held(per_sample, stride):
    """What the simulator records for a sampled controller: each sample's value held
    over its period, and one more record at t_final repeating the last sample."""
    a = np.repeat(np.asarray(per_sample, dtype=float), stride)
    return np.r_[a, a[-1]]


def test_solver_statistics_count_each_control_sample_once():
    """Ten samples at 10 ms recorded at 1 ms: percentiles over the ten values (numpy's
    percentile of the samples themselves), failures and fallbacks counted per sample."""
    us = np.array([120.0, 80.0, 95.0, 400.0, 60.0, 70.0, 75.0, 90.0, 85.0, 1000.0])
    ok = np.array([1, 1, 1, 0, 1, 1, 1, 1, 0, 1], dtype=float)
    fb = np.array([0, 0, 0, 1, 0, 0, 0, 0, 1, 1], dtype=float)
    info = {"solve_us": _held(us, 10), "solver_ok": _held(ok, 10), "fallback": _held(fb, 10)}
    t = np.arange(101) * 1e-3
    got = solver_stats(info, t, 0.01)
    assert got["solve_us_p50"] == np.percentile(us, 50)
    assert got["solve_us_p95"] == np.percentile(us, 95)
    assert got["solve_us_max"] == 1000.0
    assert (got["solver_fail_count"], got["fallback_count"]) == (2.0, 3.0)


def test_a_continuous_controller_reports_no_solver_and_no_real_time_claim():
    t = np.linspace(0.0, 1.0, 11)
    z = np.zeros((11, 2))
    m = trajectory_metrics(synthetic(t, z, z, z))
    for key in ("solve_us_p50", "solve_us_p95", "solve_us_max", "solver_fail_count",
                "fallback_count", "solve_us_p99", "period_us", "overruns"):  # fmt: skip
        assert math.isnan(m[key]), key
    assert m["realtime"] == ""


def test_overruns_are_samples_slower_than_the_latency_budget():
    """A 5 ms period whose budget is the period: three of twenty samples over 5000 us."""
    us = np.r_[np.full(17, 1500.0), [5200.0, 7000.0, 5000.1]]
    t = np.arange(20 * 5 + 1) * 1e-3
    info = {"solve_us": _held(us, 5)}
    meta = {"control_period_s": 0.005, "budget_s": 0.005}
    got = realtime_stats(info, t, meta, 0.005)
    assert (got["overruns"], got["realtime"], got["period_us"]) == (3.0, "no", 5000.0)
    assert got["solve_us_p99"] == np.percentile(us, 99)
    fast = realtime_stats({"solve_us": _held(np.full(20, 800.0), 5)}, t, meta, 0.005)
    assert (fast["overruns"], fast["realtime"]) == (0.0, "yes")
    # a planner reports seconds per plan, zero between plans: only the plans count
    plans = np.zeros(20)
    plans[[0, 10]] = [0.004, 0.006]
    got = realtime_stats({"solve_s": _held(plans, 5)}, t, meta, 0.005)
    assert (got["overruns"], got["realtime"]) == (1.0, "no")
    # measured but with no declared budget (an ideal trial): timed, no claim either way
    got = realtime_stats(info, t, {"control_period_s": 0.005}, 0.005)
    assert got["solve_us_p99"] == np.percentile(us, 99) and got["realtime"] == ""
    assert math.isnan(got["overruns"])


def test_metrics_of_a_simulated_trial_agree_with_its_arrays(dip, lqr):
    """lqr after a 5 N s push: peaks recomputed here from the recorded arrays, the
    CoP peak at least the recorded one (the monitor sees every step), and the settle
    time where the state last enters the given rest box (the push's rates of ~0.06
    rad/s stay inside the default box, so a tighter one)."""
    tr = lab.simulate(dip, lqr, lab.Impulse(5.0), t_final=3.0)
    crit = lab.FailureCriteria(rest_angle_rad=0.002, rest_rate_rads=0.01)
    m = trajectory_metrics(tr, criteria=crit)
    assert m["survived"] and m["failure"] == ""
    for i in range(2):
        assert m[f"max_q{i}_rad"] == np.abs(tr.q[:, i]).max()
        assert m[f"max_tau{i}_Nm"] == np.abs(tr.tau[:, i]).max()
    assert m["max_cop_m"] >= np.abs(tr.cop).max()
    assert 0.0 < m["settle_time_s"] < 3.0
    k = np.searchsorted(tr.t, m["settle_time_s"])
    assert (np.abs(tr.q[k:]) <= crit.rest_angle_rad).all()
    assert (np.abs(tr.v[k:]) <= crit.rest_rate_rads).all()
    assert not ((np.abs(tr.q[k - 1]) <= crit.rest_angle_rad).all()
                and (np.abs(tr.v[k - 1]) <= crit.rest_rate_rads).all())  # fmt: skip


def test_a_sampled_trial_counts_its_solver_samples(dip):
    """clqr at 10 ms over 1 s: 100 control samples, each one solve time."""
    clqr = controllers.make("clqr", dip)
    tr = lab.simulate(dip, clqr, lab.Impulse(17.0), t_final=1.0)
    m = trajectory_metrics(tr, period_s=clqr.period_s)
    stride = int(round(clqr.period_s / (tr.t[1] - tr.t[0])))
    per_sample = tr.info["solve_us"][: len(tr.t) - 1 : stride]
    assert len(per_sample) == 100
    assert m["solve_us_max"] == per_sample.max()
    assert m["fallback_count"] == np.sum(tr.info["fallback"][: len(tr.t) - 1 : stride] != 0)
