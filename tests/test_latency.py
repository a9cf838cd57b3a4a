"""The timing model (``lab.simulate(..., latency=...)``, ``[timing]``, ``--latency``) and
the real-time columns.

Oracles: the existing sensing delay line (a second implementation of a one-sample
delay), a sampled law whose every call the test records, the statics of the model
(holding torque = the gradient of the potential energy), and counts made by hand."""

from __future__ import annotations

import concurrent.futures as cf
import math
import queue
import threading
from pathlib import Path

import numpy as np
import pytest

import controllers
from controllers.base import Command
from lab.core.disturbances import Impulse
from lab.core.models import double_pendulum
from lab.engine import plan as P
from lab.engine import study as S
from lab.engine import table as T
from lab.sim.imperfections import Actuation, Sensing, latency_budget_s, latency_seconds
from lab.sim.metrics import trajectory_metrics
from lab.sim.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dip():
    return double_pendulum()


class SampledGain:
    """A sampled state feedback ``u = -K y`` (``K`` from the continuous LQR), which
    records every call: ``calls`` holds (t, y, u).  ``solve_us`` reports a chosen
    per-sample 'solve time' so that the overrun count has a known answer."""

    kind = "sampled"

    def __init__(self, model, period_s=0.01, solve_us=None):
        self.model = model
        self.period_s = period_s
        self.K = np.asarray(controllers.make("lqr", model).K, dtype=float)
        self.solve_us = solve_us
        self.calls: list = []

    def reset(self, x0):
        self.calls = []

    def control(self, t, x):
        u = -self.K @ np.asarray(x, dtype=float)
        info = {}
        if self.solve_us is not None:
            info["solve_us"] = float(self.solve_us(len(self.calls)))
        self.calls.append((t, np.array(x, dtype=float), u))
        return Command(u=u, info=info)


def test_one_period_equals_the_sensing_delay_line(dip):
    """A sampled controller with "one_period" latency (a command queue in the sample
    loop, plain plant rollout) against the same controller seeing a measurement one
    period old (Sensing.delay_s: the delay line and the measured rollout).  Same torque
    at every sample: before the push the delay line's first command, from the state
    before the trial (upright rest), is zero, the holding torque at upright rest."""
    T_s = 0.01
    a = simulate(dip, SampledGain(dip, T_s), Impulse(12.0), t_final=1.0, latency="one_period")
    b = simulate(
        dip, SampledGain(dip, T_s), Impulse(12.0), t_final=1.0, sensing=Sensing(delay_s=T_s)
    )
    assert a.failure == b.failure  # (a 1 s trial is not back at rest: "rest" for both)
    # round-off: two compiled rollouts (the plain plant and the measured one with an
    # infinite torque limit) over 1e4 RK4 steps of states of order 1
    np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.v, b.v, rtol=0, atol=1e-8)
    # torques of hundreds of N m: 1e-9 relative
    np.testing.assert_allclose(a.tau, b.tau, rtol=0, atol=1e-6)
    # and the latency really acts: the ideal trial differs by far more than round-off
    c = simulate(dip, SampledGain(dip, T_s), Impulse(12.0), t_final=1.0)
    assert np.abs(c.tau - a.tau).max() > 10.0


def test_clqr_one_period_equals_the_delay_line(dip):
    """The same equivalence for the registered QP controller (clqr, 10 ms)."""
    a = simulate(
        dip, controllers.make("clqr", dip), Impulse(15.0), t_final=1.0, latency="one_period"
    )
    b = simulate(
        dip,
        controllers.make("clqr", dip),
        Impulse(15.0),
        t_final=1.0,
        sensing=Sensing(delay_s=0.01),
    )
    # the delay line calls clqr once more, at rest (solution zero, its warm start
    # zero): the QPs are the same, but OSQP's iterates are only equal to its tolerance,
    # so the torques agree to well under 1 N m of hundreds, not to round-off
    np.testing.assert_allclose(a.tau, b.tau, rtol=0, atol=0.5)
    np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-4)  # the same, integrated over 1 s


def test_the_command_of_sample_k_acts_one_latency_later(dip):
    """The recorded torque equals the command the controller returned, shifted by the
    latency; before the first command the actuators hold the holding torque.  A half
    period (5 ms) and a period and a half (15 ms) test the remainder in steps."""
    T_s = 0.01
    for lat in (0.005, 0.015, "one_period"):
        ctrl = SampledGain(dip, T_s)
        tr = simulate(dip, ctrl, Impulse(12.0), t_final=0.3, latency=lat)
        L = latency_seconds(lat, T_s)
        for j, (t_j, _, u_j) in enumerate(ctrl.calls[:-3]):
            r = int(round((t_j + L) / 1e-3))  # the record at which command j starts acting
            # the same numbers, copied: bit for bit
            assert np.array_equal(tr.tau[r], u_j), (lat, j)
            assert np.array_equal(tr.tau[r + 9], u_j), (lat, j)  # ... and held one period
        r0 = int(round(L / 1e-3))
        assert np.array_equal(tr.tau[:r0], np.zeros((r0, dip.nu)))  # zero at upright rest


def test_the_actuators_hold_the_static_holding_torque_until_the_first_command(dip):
    """Started leaning at rest, the torque before the first command is the gravity
    torque of Eq. (1) at q0: the oracle is the gradient of the potential energy
    M g z_com(q) by central differences (statics, not the model's N(q, 0))."""
    q0 = np.array([0.05, -0.08])
    x0 = np.concatenate([q0, np.zeros(2)])
    tr = simulate(dip, SampledGain(dip, 0.01), None, t_final=0.05, x0=x0, latency="one_period")
    m_g = dip.total_mass_kg * dip.g
    h = 1e-6
    grad = [m_g * (dip.com(q0 + h * e)[1] - dip.com(q0 - h * e)[1]) / (2 * h) for e in np.eye(2)]
    # the generalised force of gravity is -dV/dq; holding it takes +dV/dq ... with the
    # lab's sign, tau = N(q, 0) = dV/dq; central differences: error O(h^2) ~ 1e-10 N m
    # times the torque scale, and the cancellation error of 1e-16 / 1e-6 * 700 N m
    np.testing.assert_allclose(tr.tau[:10], np.tile(grad, (10, 1)), rtol=0, atol=1e-6)


def test_continuous_controllers_are_sampled_at_the_actuation_period(dip):
    """lqr is a static law, so sampled at 1 kHz with one period of latency it is
    the recording SampledGain at 1 ms with one period of latency: two independent
    paths (the compiled rollout with its delay line, the Python loop with its queue)."""
    a = simulate(
        dip, controllers.make("lqr", dip), Impulse(12.0), t_final=1.0, latency="one_period"
    )
    b = simulate(dip, SampledGain(dip, 1e-3), Impulse(12.0), t_final=1.0, latency="one_period")
    # round-off over 1e4 RK4 steps, as in the delay-line test
    np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.tau, b.tau, rtol=0, atol=1e-6)
    assert a.meta["control_period_s"] == 1e-3 and a.meta["latency_s"] == 1e-3
    # Actuation.control_period_s chooses the rate: 2 ms late at 500 Hz
    c = simulate(
        dip,
        controllers.make("lqr", dip),
        Impulse(12.0),
        t_final=1.0,
        latency="one_period",
        actuation=Actuation(control_period_s=2e-3),
    )
    assert c.meta["latency_s"] == 2e-3 and c.meta["sensing"]["delay_s"] == 0.0


def test_ideal_is_the_default_bit_for_bit(dip):
    for ctrl in ("lqr", "clqr"):
        a = simulate(dip, controllers.make(ctrl, dip), Impulse(15.0), t_final=0.5)
        b = simulate(dip, controllers.make(ctrl, dip), Impulse(15.0), t_final=0.5, latency=0.0)
        assert np.array_equal(a.x, b.x) and np.array_equal(a.tau, b.tau)
        assert b.meta["latency"] == "ideal"


@pytest.mark.parametrize(
    "latency, words",
    [
        ("two_periods", "latency = 'two_periods' is not allowed"),
        (-1e-3, "latency = -0.001 is not allowed"),
        (True, "latency = True is not allowed"),
        (1.5e-4, "whole number of simulation steps"),
    ],
)
def test_bad_latency_is_a_value_error_naming_it(dip, latency, words):
    with pytest.raises(ValueError, match=words.replace("(", r"\(")):
        simulate(dip, SampledGain(dip), None, t_final=0.1, latency=latency)


def test_a_continuous_latency_must_be_whole_control_periods(dip):
    with pytest.raises(ValueError, match="latency = 0.0015 is not allowed for a continuous"):
        simulate(dip, controllers.make("lqr", dip), None, t_final=0.1, latency=1.5e-3)


def test_an_overrunning_controller_is_simulated_and_counted(dip):
    """Every third sample 'takes' 12 ms against the 10 ms budget of one period: the
    trial is still simulated with the declared latency (equal to the honest one) and
    the metrics count the overruns."""
    slow = SampledGain(dip, 0.01, solve_us=lambda j: 12000.0 if j % 3 == 0 else 3000.0)
    fast = SampledGain(dip, 0.01, solve_us=lambda j: 3000.0)
    # a small push the 10 ms-late gain survives, so that all 100 samples count
    a = simulate(dip, slow, Impulse(2.0), t_final=1.0, latency="one_period")
    b = simulate(dip, fast, Impulse(2.0), t_final=1.0, latency="one_period")
    assert a.recovered and np.array_equal(a.x, b.x)  # the measured time changes nothing
    m = trajectory_metrics(a, period_s=0.01)
    assert m["overruns"] == 34  # samples 0, 3, ..., 99 of 100
    assert m["realtime"] == "no"
    assert m["period_us"] == 1e4
    # 34 % of the samples at 12000 us: the 99th percentile is 12000
    assert m["solve_us_p99"] == 12000.0
    mb = trajectory_metrics(b, period_s=0.01)
    assert mb["overruns"] == 0 and mb["realtime"] == "yes"
    # a continuous law reports no solve time: not measured, not claimed
    c = simulate(
        dip, controllers.make("lqr", dip), Impulse(10.0), t_final=1.0, latency="one_period"
    )
    mc = trajectory_metrics(c)
    assert math.isnan(mc["overruns"]) and mc["realtime"] == "" and mc["period_us"] == 1000.0


def test_budget():
    assert latency_budget_s("one_period", 0.01) == 0.01
    assert latency_budget_s(0.004, 0.01) == 0.004  # ready when it is due to act
    assert latency_budget_s(0.03, 0.01) == 0.01  # the next sample needs the processor
    assert latency_budget_s("ideal", 0.01) == 0.01


# --- the study key, the plan, the table ---------------------------------------------


def _small(timing=None, controllers_=("lqr",)):
    data = {
        "study": {"name": "small-rt"},
        "disturbance": {"kind": "impulse", "impulse_Ns": [5.0]},
        "controller": [{"name": c} for c in controllers_],
    }
    if timing is not None:
        data["timing"] = timing
    return S.from_dict(data)


def test_timing_key():
    assert _small().timing is None
    assert _small({"latency": "one_period"}).timing.latency == "one_period"
    assert _small({"latency": 0.02}).timing.latency == 0.02
    with pytest.raises(ValueError, match=r"\[timing\] latency = 'late' is not allowed"):
        _small({"latency": "late"})
    with pytest.raises(ValueError, match=r"unknown key \[timing\] delay"):
        _small({"delay": 1})
    assert "timing" not in _small().as_dict()  # the manifests of other studies unchanged


def test_the_plan_carries_a_latency_only_when_it_is_not_ideal():
    ideal = P.base_desc(_small(), _small().controllers[0], "fp")
    declared_ideal = _small({"latency": "ideal"})
    assert P.base_desc(declared_ideal, declared_ideal.controllers[0], "fp") == ideal
    late = _small({"latency": "one_period"})
    assert P.base_desc(late, late.controllers[0], "fp")["timing"] == {"latency": "one_period"}


def test_measured_columns_are_timing_columns():
    for col in ("solve_us_p99", "overruns", "realtime"):
        assert col in T.TIMING_COLUMNS
    assert "period_us" not in T.TIMING_COLUMNS  # declared, not measured


def test_realtime_fig6_loads_and_runs_without_nmpc_rt(tmp_path):
    """The shipped study, minus nmpc_rt while that controller is not registered: it
    loads, declares one-period latency for every controller, and is runnable."""
    text = (ROOT / "studies" / "realtime-fig6.toml").read_text()
    st = S.load(ROOT / "studies" / "realtime-fig6.toml")
    assert st.timing.latency == "one_period"
    names = [c.name for c in st.controllers]
    assert names == ["lqr", "lqr_sat", "clqr", "copr", "copr_hip", "nmpc_rt", "nmpc"]
    if "nmpc_rt" not in controllers.available():
        text = text.replace('[[controller]]\nname = "nmpc_rt"\n', "")
    path = tmp_path / "realtime-fig6.toml"
    path.write_text(text)
    st = S.load(path)
    kinds = S.check_runnable(st)
    assert kinds[("clqr", "lookahead 1.0 s")] == "sampled"


def test_max_impulse_latency_flag(tmp_path, capsys):
    """``balance-lab max-impulse lqr --latency one_period`` on a coarse bracket: the
    real-time columns are printed and the number is the last line."""
    from lab import cli

    args = ["max-impulse", "lqr", "--latency", "one_period", "--resolution", "1"]
    args += ["--high", "12", "--probes", "3", "--out", str(tmp_path), "--jobs", "1"]
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    assert "realtime" in out and "period_us" in out and "one_period" in out
    value = float(out.strip().splitlines()[-1])
    # Oracle: the simulator itself with the latency, at the number and 1 N s above
    model = double_pendulum()
    lqr = controllers.make("lqr", model)
    assert simulate(model, lqr, Impulse(value), latency="one_period").recovered
    assert not simulate(model, lqr, Impulse(value + 1.0), latency="one_period").recovered
    assert cli.main(["max-impulse", "lqr", "--latency", "late", "--out", str(tmp_path)]) != 0
    err = capsys.readouterr().err
    assert "latency = 'late' is not allowed" in err and "Traceback" not in err


def test_the_real_time_columns_join_only_tables_with_timing(tmp_path):
    """A one-case grid study with and without ``[timing]``: the real-time columns and
    the latency appear only with it; without it the table keeps its old columns."""
    from lab import run

    plain = _small()
    timed = S.from_dict(
        {
            "study": {"name": "small-rt-timed"},
            "disturbance": {"kind": "impulse", "impulse_Ns": [5.0]},
            "controller": [{"name": "lqr"}],
            "timing": {"latency": "one_period"},
        }
    )
    tables, _ = run.run_studies([plain, timed], out=tmp_path, jobs=1, write=False)
    a, b = tables["small-rt"], tables["small-rt-timed"]
    for col in ("latency", *T.REALTIME_COLUMNS):
        assert col not in a.columns and col in b.columns
    row = b.iloc[0]
    assert row["latency"] == "one_period" and row["period_us"] == 1000.0
    assert row["realtime"] == "" or (
        isinstance(row["realtime"], float) and math.isnan(row["realtime"])
    )
    assert bool(a.iloc[0]["survived"]) and bool(row["survived"])  # lqr survives 5 N s either way
    # the one-period trial is not the ideal one: its case and its CoP peak differ
    assert a.iloc[0]["case_key"] != row["case_key"]
    assert a.iloc[0]["max_cop_m"] != row["max_cop_m"]


def test_an_early_stop_between_records_reports_the_failure_itself(dip):
    """A 0.2 ms controller (nmpc's period) stopped at its failure: the records are
    coarser than the period, so the stop falls inside a record's group of periods.
    The failure reported is the one the full trial reports, not the NaN after the stop
    (it was 'normal force down to nan N')."""
    for lat in ("ideal", "one_period"):
        full = simulate(dip, SampledGain(dip, 2e-4), Impulse(12.0), t_final=0.2, latency=lat)
        cut = simulate(
            dip,
            SampledGain(dip, 2e-4),
            Impulse(12.0),
            t_final=0.2,
            latency=lat,
            stop_on_failure=True,
        )
        assert full.failure == "cop"  # plain LQR loses the foot at 12 N s within ms
        # the same failure at the same record; the detail's extremes cover only the
        # intervals simulated before the stop, so they may be narrower
        assert (cut.failure, cut.failure_time) == (full.failure, full.failure_time)
        assert "nan" not in cut.failure_detail


class Recording(cf.Executor):
    """Runs the cases one by one on a background thread, in submission order, and
    records at every ``submit`` the controllers of the cases then in flight (the new
    one included), so that a test can see what ran beside what."""

    def __init__(self):
        self.pending: queue.Queue = queue.Queue()
        self.inflight: dict[int, str] = {}
        self.seen: list[tuple[str, ...]] = []
        self.lock = threading.Lock()
        threading.Thread(target=self._work, daemon=True).start()

    def _work(self):
        while True:
            fut, fn, desc = self.pending.get()
            try:
                fut.set_result(fn(desc))
            except Exception as err:  # noqa: BLE001 - handed to the driver as it is
                fut.set_exception(err)
            with self.lock:
                del self.inflight[id(fut)]

    def submit(self, fn, /, desc):
        fut = cf.Future()
        name = desc.get("controller", {}).get("name", "bound")
        with self.lock:
            self.inflight[id(fut)] = name
            self.seen.append(tuple(sorted(self.inflight.values())))
        self.pending.put((fut, fn, desc))
        return fut


def _searched(exclusive=None):
    timing = {"latency": "one_period"}
    if exclusive is not None:
        timing["exclusive"] = exclusive
    return S.from_dict(
        {
            "study": {"name": "small-alone"},
            "disturbance": {"kind": "impulse"},
            "search": {"low_Ns": 0.0, "high_Ns": 12.0, "resolution_Ns": 1.0, "probes": 3},
            "controller": [{"name": "lqr"}, {"name": "lqr_sat"}],
            "timing": timing,
        }
    )


def test_exclusive_cases_run_first_with_nothing_beside_them(tmp_path):
    """``[timing] exclusive = ["lqr"]``: every lqr case is submitted when nothing is in
    flight and nothing joins it, all of them before any other case, even with no
    window on the submissions; the table is the one without the key, case keys
    included (only the schedule changes)."""
    from lab import run

    ex = Recording()
    tables, _ = run.run_studies(
        [_searched(["lqr"])], out=tmp_path / "alone", executor=ex, window=None, write=False
    )
    lqr_at = [i for i, names in enumerate(ex.seen) if "lqr" in names]
    assert lqr_at and all(ex.seen[i] == ("lqr",) for i in lqr_at)
    assert lqr_at == list(range(len(lqr_at)))  # first, before any lqr_sat case
    assert any(len(names) > 1 for names in ex.seen)  # the others did run side by side
    free, _ = run.run_studies([_searched()], out=tmp_path / "free", jobs=1, write=False)
    a, b = tables["small-alone"], free["small-alone"]
    assert T.table_equal(a, b, ignore=())
    assert list(a["case_key"]) == list(b["case_key"])


def test_exclusive_names_a_controller_of_the_study():
    assert _searched(["lqr", "lqr_sat"]).timing.exclusive == ("lqr", "lqr_sat")
    with pytest.raises(ValueError, match=r"\[timing\] exclusive = \['copr'\] is not allowed"):
        _searched(["copr"])
    with pytest.raises(ValueError, match=r"exclusive = 'lqr' is not allowed: it must be"):
        _searched("lqr")
