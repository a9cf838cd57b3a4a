"""The runner: bisection, metrics, executors (serial, process pool, Dask), resume,
error recording, reproducibility.

Small studies use the lab's standard trial (5 s, dt 0.1 ms, the paper's foot): a
trial costs ~50 ms after a ~0.5 s compile, so nothing here shortens the trial or
changes what counts as a failure.  They use lqr / lqr_sat / copr only; the one
clqr test skips when clqr is not registered.
"""

from __future__ import annotations

import concurrent.futures as cf
import math
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

import controllers
import lab
from lab.core.disturbances import Impulse
from lab.core.failure import FailureCriteria
from lab.core.models import double_pendulum
from lab.engine import cases, executors, plan, runner, store
from lab.engine import search as engine_search
from lab.engine import study as S
from lab.engine import table as T
from lab.sim import metrics
from lab.sim.simulate import simulate

SEARCH = """
[study]
name = "{name}"
[disturbance]
kind = "impulse"
[search]
low_Ns = 0.0
high_Ns = 30.0
resolution_Ns = 0.5
probes = 7
[[controller]]
name = "lqr"
[[controller]]
name = "lqr_sat"
[[controller]]
name = "copr"
"""

GRID = """
[study]
name = "{name}"
[disturbance]
impulse_Ns = [5.0, 12.0, 20.0]
[[controller]]
name = "lqr"
[[controller]]
name = "lqr_sat"
"""


# Tables compare bit for bit except case_key (the last column), which hashes the
# lab's source as well: other work in a shared tree may edit it between two runs.
KEY = ("case_key",)


def execute(studies, **kw):
    """The engine's run (no file written but the store): ``({study: table}, stats)``."""
    results, stats = runner.execute(studies, **kw)
    return {name: res.table for name, res in results.items()}, stats


def study(tmp_path, text, name="small", **fmt):
    p = tmp_path / f"{name}.toml"
    p.write_text(text.format(name=name, **fmt))
    return S.load(p)


# --- bisection on a plain function (the oracle is the function's own threshold) -------


def spec(low=0.0, high=20.0, res=0.1, probes=5):
    return S.SearchSpec(low_Ns=low, high_Ns=high, resolution_Ns=res, probes=probes)


def test_bisection_finds_a_known_threshold():
    calls = []

    def survives(x):
        calls.append(x)
        return x < 7.35

    s = engine_search.bisect(spec(), survives)
    out = s.summary()
    assert out["max_impulse_Ns"] == 7.3 and out["first_failure_Ns"] == 7.4
    assert out["monotone"] and out["outcome"] == "bracketed"
    # 5 probes (0, 5, 10, 15, 20), then bisection of 50 grid steps: ceil(log2 50) = 6.
    assert len(calls) == len(set(calls)) <= 5 + 6
    assert all(round(x * 10) == x * 10 for x in calls)  # on the 0.1 N s grid


def test_bisection_reports_non_monotone_probes():
    # Survives below 5 and again at 10: the probe at 10 reveals it; the result is the
    # edge below the first failure.
    s = engine_search.bisect(spec(), lambda x: x < 4.05 or abs(x - 10.0) < 1e-9)
    out = s.summary()
    assert not out["monotone"] and out["non_monotone_Ns"] == "10"
    assert out["max_impulse_Ns"] == 4.0


def test_bisection_at_the_bracket_ends():
    top = engine_search.bisect(spec(), lambda x: True).summary()
    assert top["max_impulse_Ns"] == 20.0 and "whole bracket" in top["outcome"]
    assert math.isnan(top["first_failure_Ns"])
    low = engine_search.bisect(spec(), lambda x: False).summary()
    assert math.isnan(low["max_impulse_Ns"]) and "low end" in low["outcome"]


# --- metrics (oracles: hand-computed values on synthetic signals) -----------------------


def test_metrics_on_a_synthetic_trajectory():
    t = np.linspace(0.0, 1.0, 1001)  # 1 ms samples
    q = np.column_stack([0.2 * np.exp(-10 * t), -0.1 * np.exp(-10 * t)])
    v = np.gradient(q, t, axis=0)
    tau = np.column_stack([3.0 * t, np.full_like(t, 2.0)])  # ramp 3 N m/s, constant 2 N m
    traj = SimpleNamespace(
        t=t,
        q=q,
        v=v,
        tau=tau,
        cop=np.full_like(t, 0.05),
        f_normal=np.full_like(t, 686.7),
        info={},
        monitor={
            "cop_min": np.full(1000, -0.02),
            "cop_max": np.full(1000, 0.07),
            "f_normal_min": np.full(1000, 600.0),
        },
        recovered=True,
        failure=None,
        failure_time=None,
        failure_detail="",
    )
    crit = FailureCriteria(rest_angle_rad=0.05, rest_rate_rads=0.1)
    m = metrics.trajectory_metrics(traj, crit)
    assert m["max_cop_m"] == 0.07  # the per-step monitor, not the recorded samples
    assert m["min_normal_N"] == 600.0
    assert m["max_q0_rad"] == 0.2 and m["max_tau1_Nm"] == 2.0
    # 1e-9 relative: finite differences of an exact ramp, rounding only.
    assert m["max_dtau0_Nmps"] == pytest.approx(3.0, rel=1e-9)
    # effort = int_0^1 (9 t^2 + 4) dt = 3 + 4 = 7; the trapezoid rule errs by
    # 9 h^2 / 6 = 1.5e-6 with h = 1 ms.
    assert m["effort_N2m2s"] == pytest.approx(7.0, abs=2e-6)
    # Settled when 0.2 e^(-10 t) <= 0.05 and 2 e^(-10 t) <= 0.1: t = ln(20)/10 = 0.2996 s,
    # to the next 1 ms sample.
    assert m["settle_time_s"] == pytest.approx(0.3, abs=1.01e-3)
    assert math.isnan(m["solve_us_p50"])


def test_metrics_of_a_failed_trial_stop_at_the_failure():
    # After the failure the flat-foot model no longer holds: a CoP of 50 m as the
    # normal force vanishes must not become the trial's peak.
    t = np.linspace(0.0, 1.0, 11)  # 0.1 s samples
    cop = np.where(t <= 0.5, 0.1, 50.0)
    traj = SimpleNamespace(
        t=t,
        q=np.zeros((11, 2)),
        v=np.zeros((11, 2)),
        tau=np.column_stack([np.where(t <= 0.5, 1.0, 1e4), np.zeros(11)]),
        cop=cop,
        f_normal=np.full(11, 600.0),
        info={},
        monitor={"cop_min": cop[:-1], "cop_max": cop[:-1], "f_normal_min": np.full(10, 600.0)},
        recovered=False,
        failure="cop",
        failure_time=0.5,
        failure_detail="",
    )
    m = metrics.trajectory_metrics(traj)
    assert m["max_cop_m"] == 0.1 and m["max_tau0_Nm"] == 1.0
    # (1 N m)^2 over 0.5 s; 1e-12 relative: a sum of five trapezoids, rounding only.
    assert m["effort_N2m2s"] == pytest.approx(0.5, rel=1e-12)
    assert math.isnan(m["settle_time_s"]) and m["failure"] == "cop"


def test_solver_stats_take_one_value_per_control_sample():
    # Period 10 ms, records every 1 ms: each sample's info is held over 10 records.
    per_sample = np.arange(1.0, 101.0)  # 100 samples: 1..100 us
    held = np.append(np.repeat(per_sample, 10), per_sample[-1])
    t = np.arange(len(held)) * 1e-3
    fb = np.zeros_like(held)
    fb[:10] = 1.0  # the first sample fell back
    out = metrics.solver_stats({"solve_us": held, "fallback": fb}, t, 0.01)
    assert out["solve_us_max"] == 100.0
    assert out["solve_us_p50"] == np.percentile(per_sample, 50)
    assert out["fallback_count"] == 1.0


# --- a real search, checked by direct simulation ------------------------------------------


@pytest.fixture(scope="module")
def serial_search(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("serial")
    st = study(tmp, SEARCH)
    tables, stats = lab.run_studies([st], out=tmp / "out", jobs=1)
    return st, tables["small"], stats, tmp


def test_search_orders_the_controllers_as_the_paper(serial_search):
    _, table, _, _ = serial_search
    v = dict(zip(table["controller"], table["max_impulse_Ns"]))
    assert v["lqr"] < v["lqr_sat"] < v["copr"]  # Fig. 6's ordering
    assert table["monotone"].all() and (table["outcome"] == "bracketed").all()
    assert (table["error"] == "").all()


def test_search_result_holds_in_direct_simulations(serial_search):
    # Independent of the runner's plumbing: lab.simulate itself, at the result and
    # one resolution step above it.
    st, table, _, _ = serial_search
    model = double_pendulum()
    crit = st.criteria
    for _, row in table.iterrows():
        ctrl = controllers.make(row["controller"], model)
        below = simulate(model, ctrl, Impulse(row["max_impulse_Ns"]), criteria=crit)
        above = simulate(model, ctrl, Impulse(row["max_impulse_Ns"] + 0.5), criteria=crit)
        assert below.recovered, row["controller"]
        assert not above.recovered, row["controller"]
        assert above.failure == row["first_failure"]


def test_search_table_carries_the_paper_column(serial_search):
    _, table, _, _ = serial_search
    t = table.set_index("controller")
    assert t.loc["copr", "paper_max_impulse_Ns"] == 23.0
    assert t.loc["copr", "paper_note"] == "stated in text, Section III.A"
    assert math.isnan(t.loc["lqr", "paper_max_impulse_Ns"])
    assert t.loc["lqr", "paper_note"] == "bar chart only, no number published"
    for col in ("bound_Ns", "fraction_of_bound", "max_cop_m", "settle_time_s", "solve_us_p50"):
        assert col in table


def test_a_second_run_takes_every_case_from_the_store(serial_search):
    st, table, stats, tmp = serial_search
    assert stats.computed > 0 and stats.from_store == 0
    again, stats2 = execute([st], out=tmp / "out", jobs=1)
    assert stats2.computed == 0 and stats2.from_store == stats.computed
    assert T.table_equal(table, again["small"], ignore=())
    # Each probe is a stored case of the study, readable as a DataFrame.
    cases = lab.read_cases(tmp / "out", study="small")
    assert len(cases) == stats.computed
    assert set(cases["role"]) == {"probe"}


class Interrupted(Exception):
    pass


class StopAfter(cf.Executor):
    """In-process, but the run dies (as if killed) when case ``n + 1`` is submitted."""

    def __init__(self, n):
        self.n = n

    def submit(self, fn, /, desc):
        if self.n == 0:
            raise Interrupted
        self.n -= 1
        fut = cf.Future()
        fut.set_result(fn(desc))
        return fut


def test_an_interrupted_search_resumes_without_redoing_probes(serial_search, tmp_path):
    st, table, stats, _ = serial_search
    with pytest.raises(Interrupted):
        execute([st], out=tmp_path, executor=StopAfter(9), window=1)
    assert len(lab.read_cases(tmp_path)) == 9
    tables, resumed = execute([st], out=tmp_path, jobs=1)
    assert resumed.from_store == 9 and resumed.computed == stats.computed - 9
    assert T.table_equal(table, tables["small"], ignore=KEY)


def test_workers_build_each_continuous_controller_once(serial_search):
    st, _, _, _ = serial_search
    c = st.controllers[0]
    desc = {
        **plan.base_desc(st, c, "test"),
        "disturbance": plan.dist_desc(st, impulse_Ns=1.0),
    }
    cases.run_case(desc)
    key = store.case_key({"model": desc["model"], "controller": desc["controller"]})
    n, obj = len(cases._CONTROLLERS), cases._CONTROLLERS[key]
    cases.run_case({**desc, "disturbance": plan.dist_desc(st, impulse_Ns=2.0)})
    assert len(cases._CONTROLLERS) == n and cases._CONTROLLERS[key] is obj


def test_process_pool_gives_the_serial_table_bit_for_bit(serial_search, tmp_path):
    st, table, _, _ = serial_search
    tables, stats = lab.run_studies([st], out=tmp_path, jobs=2)
    assert "process pool" in stats.executor
    assert T.table_equal(table, tables["small"], ignore=KEY)
    csv = (tmp_path / "small" / "table.csv").read_text().splitlines()
    ref = (serial_search[3] / "out" / "small" / "table.csv").read_text().splitlines()
    assert [r.rsplit(",", 1)[0] for r in csv] == [r.rsplit(",", 1)[0] for r in ref]


def test_dask_local_cluster_gives_the_serial_table(serial_search, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    st, table, _, _ = serial_search
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        tables, stats = execute([st], out=tmp_path, scheduler=cluster.scheduler_address)
    assert "dask" in stats.executor and stats.computed > 0
    assert T.table_equal(table, tables["small"], ignore=KEY)


# --- grids, errors, bounds ----------------------------------------------------------------


def test_grid_study_has_one_row_per_case(tmp_path):
    st = study(tmp_path, GRID)
    table = lab.run_study(st, out=tmp_path / "out", jobs=1)
    assert len(table) == 6
    assert list(table["impulse_Ns"]) == [5.0, 12.0, 20.0] * 2
    lqr = table[table["controller"] == "lqr"].set_index("impulse_Ns")
    # lqr survives 8.5 N s and no more in this lab; 5 survives, 12 fails on the CoP.
    assert bool(lqr.loc[5.0, "survived"]) and not bool(lqr.loc[12.0, "survived"])
    assert lqr.loc[12.0, "failure"] == "cop"
    assert lqr.loc[5.0, "max_cop_m"] < 0.1 <= lqr.loc[12.0, "max_cop_m"]
    for name in ("table.csv", "table.md", "manifest.json"):
        assert (tmp_path / "out" / "small" / name).exists()


def test_run_case_records_an_exception_instead_of_raising():
    st_desc = {
        "kind": "trial",
        "model": {"builder": "double_pendulum", "params": {}},
        "controller": {"name": "lqr", "params": {}},
        "disturbance": {
            "kind": "impulse",
            "impulse_Ns": 1.0,
            "link": -1,
            "at_frac": 0.5,
            "t_s": 0.0,
        },
        "simulation": {"t_final_s": 1.0, "dt_s": 3e-4, "record_dt_s": 1e-3},
        "failure": S.params_dict(
            S.from_dict(
                {"disturbance": {"impulse_Ns": [1.0]}, "controller": [{"name": "lqr"}]}
            ).failure
        ),
        "trajectory_dt_s": None,
        "code": "test",
    }
    rec = cases.run_case(st_desc)
    assert rec["status"] == "error" and "t_final" in rec["error"]


class FailingExecutor(cf.Executor):
    """Runs cases in-process, but the case at ``bad_Ns`` fails as a lost worker would."""

    def __init__(self, bad_Ns):
        self.bad = bad_Ns

    def submit(self, fn, /, desc):
        fut = cf.Future()
        if desc.get("disturbance", {}).get("impulse_Ns") == self.bad:
            fut.set_exception(RuntimeError("worker lost"))
        else:
            fut.set_result(fn(desc))
        return fut


def test_a_failing_case_is_recorded_and_the_study_goes_on(tmp_path):
    st = study(tmp_path, GRID)
    tables, stats = execute(
        [st], out=tmp_path / "out", executor=FailingExecutor(12.0), window=1
    )
    table = tables["small"]
    bad = table[table["impulse_Ns"] == 12.0]
    assert (bad["error"] == "RuntimeError: worker lost").all()
    assert (table[table["impulse_Ns"] != 12.0]["error"] == "").all()
    assert stats.errors == 2
    stored = lab.read_cases(tmp_path / "out", study="small")
    assert (stored["status"] == "error").sum() == 2


def test_bound_columns_without_lab_bound_are_nan_and_say_so(tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "bound_available", lambda: (False, "lab.analysis.bound missing"))
    st = study(tmp_path, GRID + "[bound]\nenabled = true\n")
    res = runner.execute_one(st, out=tmp_path / "out", jobs=1)
    table = res.table
    assert table["bound_Ns"].isna().all() and table["fraction_of_bound"].isna().all()
    assert any("lab.analysis.bound missing" in n for n in res.notes)


def test_bound_columns_come_from_recoverability_bound(tmp_path, monkeypatch):
    # A stand-in bound (in-process executor, so the patch reaches the worker); the
    # real one costs tens of seconds and has its own tests.
    seen = {}

    def fake_bound(model, disturbance_point, foot, criteria, **kw):
        seen.update(point=disturbance_point, foot=foot, nq=model.nq)
        return SimpleNamespace(impulse_Ns=25.0, success=True, status="fake")

    monkeypatch.setattr(lab.analysis.bound, "recoverability_bound", fake_bound)
    monkeypatch.setattr(runner, "bound_available", lambda: (True, ""))
    st = study(tmp_path, GRID + "[bound]\nenabled = true\n")
    table = runner.execute_one(st, out=tmp_path / "out", jobs=1).table
    assert seen == {"point": (-1, 0.5), "foot": (-0.1, 0.1), "nq": 2}
    assert (table["bound_Ns"] == 25.0).all()
    np.testing.assert_array_equal(table["fraction_of_bound"], table["impulse_Ns"] / 25.0)


def test_sampled_controller_in_a_study(tmp_path):
    if "clqr" not in controllers.available():
        pytest.skip("clqr is not registered yet (controllers/clqr.py)")
    st = S.from_dict(
        {
            "study": {"name": "clqr-one"},
            "disturbance": {"impulse_Ns": [5.0]},
            "controller": [{"name": "clqr"}],
        }
    )
    table = runner.execute_one(st, jobs=1, out=tmp_path).table
    row = table.iloc[0]
    assert row["error"] == "" and bool(row["survived"])
    assert row["solve_us_p50"] > 0 and row["solve_us_max"] >= row["solve_us_p95"]
    assert row["fallback_count"] >= 0


@pytest.mark.slow
def test_paper_ordering_with_clqr(serial_search):
    # Fig. 6 and Section III.A: lqr < lqr_sat < clqr < copr.  lqr, lqr_sat and copr
    # come from the store of the serial search above; only clqr runs here.
    if "clqr" not in controllers.available():
        pytest.skip("clqr is not registered yet (controllers/clqr.py)")
    _, _, _, tmp = serial_search
    text = SEARCH + '[[controller]]\nname = "clqr"\nparams = {{ horizon_s = 1.0 }}\n'
    st = study(tmp, text, name="small-clqr")
    tables, stats = execute([st], out=tmp / "out", jobs=2)
    v = dict(zip(tables["small-clqr"]["controller"], tables["small-clqr"]["max_impulse_Ns"]))
    assert v["lqr"] < v["lqr_sat"] < v["clqr"] < v["copr"]
    assert stats.from_store >= 3 * 7  # the other three searches' probes at least


def test_table_equal_ignores_only_the_timing_columns():
    a = pd.DataFrame({"x": [1.0, math.nan], "solve_us_p50": [3.0, 4.0]})
    b = a.assign(solve_us_p50=[5.0, 6.0])
    assert T.table_equal(a, b) and not T.table_equal(a, b, ignore=())
    assert not T.table_equal(a, a.assign(x=[1.0 + 1e-15, math.nan]))


def test_without_dask_the_scheduler_option_says_what_to_install(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "dask.distributed", None)  # import fails
    with pytest.raises(ValueError, match=r"balance-lab\[distributed\]"):
        with executors.make_executor(scheduler="tcp://127.0.0.1:1"):
            pass


def test_the_code_fingerprint_skips_the_reports_and_the_cli(tmp_path, monkeypatch):
    """Editing a plot invalidates no stored case; editing the physics does."""
    from lab.core.paper import ROOT

    for part in ("reports", "cli", "core"):
        probe = ROOT / "lab" / part / "_fingerprint_probe.py"
        before = cases.code_fingerprint()
        try:
            probe.write_text("X = 1\n")
            after = cases.code_fingerprint()
        finally:
            probe.unlink()
        assert (after == before) == (part in ("reports", "cli")), part


def test_every_kind_of_study_runs_in_one_session(tmp_path, monkeypatch):
    """A TOML grid and a Python study in one execute: one session, one store, a run
    recorded for each; each result states its kind, and the grid's table is the one it
    has alone."""
    from lab.engine import atlas as A
    from lab.engine import python_study as P

    (tmp_path / "fake_kind_study.py").write_text(
        "COLUMNS = ('a', 'b')\nMODEL = 'double_pendulum'\nFOOT_M = (-0.1, 0.1)\n\n\n"
        "def run(name, **variant):\n"
        "    return {'summary': {'b': 2.0, 'a': 1.0, 'c': name}, 'trajectory': None}\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    py = P.PythonStudy("fake-py", "a fake", "fake_kind_study", S.ModelSpec("double_pendulum"))
    st = study(tmp_path, GRID)
    results, stats = runner.execute([st, py], out=tmp_path / "out", jobs=1)
    assert set(runner.PLANNERS) == {S.Study, P.PythonStudy, A.AtlasSpec}
    assert (results["small"].kind, results["fake-py"].kind) == ("grid", "python")
    assert stats.computed == 2 * 3 + 1
    row = results["fake-py"].table.iloc[0]
    assert list(results["fake-py"].table.columns) == ["study", "a", "b", "c"]
    assert (row["a"], row["b"], row["c"]) == (1.0, 2.0, "fake-py")
    alone = runner.execute_one(st, out=tmp_path / "out", jobs=1).table
    assert T.table_equal(alone, results["small"].table, ignore=())
    assert len(store.read_cases(tmp_path / "out", study="fake-py")) == 1
    assert len(store.read_cases(tmp_path / "out", study="small")) == 2 * 3
