"""lab.simulate as one entry point over engines, and the engine-neutral sampled loop
(lab.sim.sampling) that every engine calling a controller from Python shares."""

import dataclasses
import math
import sys
import types

import numpy as np
import pandas as pd
import pytest

import lab
from controllers.base import Command
from lab.core.contact import Contact
from lab.sim import engines, sampling
from lab.sim.trajectory import frame_columns
from lab.sim.trial import Trial


class Hold:
    """A sampled controller that commands a constant torque (it never fails to answer)."""

    kind = "sampled"

    def __init__(self, model, period_s=0.01):
        self.model, self.period_s = model, period_s

    def reset(self, x0):
        pass

    def control(self, t, x):
        return Command(u=np.zeros(self.model.nq), info={"t_sample_s": t})


@pytest.fixture
def fake(monkeypatch, dip):
    """An engine ``fake`` registered in ENGINES that keeps the trial it receives, and a
    model that declares it.  Its module sets no ``FOOT``: it has a foot (the default)."""
    seen = []
    module = types.ModuleType("fake_engine_for_tests")
    module.run = lambda trial: seen.append(trial) or "ran"
    monkeypatch.setitem(sys.modules, module.__name__, module)
    monkeypatch.setitem(engines.ENGINES, "fake", module.__name__)
    return dataclasses.replace(dip, engines=("lab", "fake")), seen, module


def test_an_unknown_engine_is_refused_naming_it(dip, lqr):
    with pytest.raises(ValueError, match=r"engine = 'bullet' is not allowed: choose one of"):
        lab.simulate(dip, lqr, None, t_final=0.01, engine="bullet")


def test_a_model_without_the_engine_is_refused(dip, lqr):
    mujoco_only = dataclasses.replace(dip, engines=("mujoco",))
    with pytest.raises(ValueError, match=r"engine = 'lab' is not allowed for model .* 'mujoco'"):
        lab.simulate(mujoco_only, lqr, None, t_final=0.01, engine="lab")
    # no engine named: the model's first
    assert lab.simulate(mujoco_only, lqr, None, t_final=0.01, dt=2e-4).meta["engine"] == "mujoco"
    assert lab.simulate(dip, lqr, None, t_final=0.01).meta["engine"] == "lab"
    with pytest.raises(ValueError, match="no engine"):
        lab.simulate(types.SimpleNamespace(name="bare", nq=2), lqr, None, t_final=0.01)


def test_the_planar_models_run_in_both_engines():
    for model in (lab.double_pendulum(), lab.planar_biped()):
        assert model.engines == ("lab", "mujoco")
        assert set(model.engines) <= set(engines.ENGINES)


def test_a_registered_engine_receives_the_checked_trial(fake, lqr):
    model, seen, _ = fake
    push = lab.Push(100.0, 0.1, link=0)
    out = lab.simulate(
        model, lqr, [lab.Impulse(3.0), None, push], t_final=0.5, dt=1e-3, engine="fake"
    )
    assert out == "ran" and len(seen) == 1
    trial = seen[0]
    assert isinstance(trial, Trial) and trial.engine == "fake"
    assert trial.model is model and trial.controller is lqr
    assert trial.disturbances == (lab.Impulse(3.0), push)  # the None dropped
    assert trial.n_steps == 500 and trial.dt == 1e-3 and trial.t_final == 0.5
    np.testing.assert_array_equal(trial.x0, np.zeros(4))  # upright rest
    assert trial.contact == Contact() and trial.criteria == lab.FailureCriteria()
    assert trial.latency == "ideal" and trial.timing.period_s is None  # ideal continuous
    W, at, fx, p = trial.channels()
    np.testing.assert_array_equal(W, [[0.0, 1.0], [1.0, 0.0]])  # top link, then link 0
    assert p[0, 0] == 3.0 and p.sum() == 3.0
    # the push: 100 N over 100 steps of 1 ms, 10 N s in all
    assert math.isclose(fx[1].sum() * 1e-3, 10.0, rel_tol=1e-12)


def test_an_engine_with_a_foot_has_its_contact_checked_against_the_step(fake, lqr, dip):
    model, seen, module = fake
    soft = Contact(timeconst_s=1e-4)  # one step of 1e-4 s: below the two steps allowed
    with pytest.raises(ValueError, match="timeconst_s = 0.0001 is not allowed with dt"):
        lab.simulate(model, lqr, None, t_final=0.01, engine="fake", contact=soft)
    module.FOOT = False  # an engine on the paper's foot rule does not check it
    lab.simulate(model, lqr, None, t_final=0.01, engine="fake", contact=soft)
    assert seen[-1].contact is soft
    tr = lab.simulate(dip, lqr, None, t_final=0.01, contact=soft)  # the lab's own: no foot
    assert tr.recovered


def test_bad_contact_and_a_missing_engine_module_are_value_errors(monkeypatch, dip, lqr):
    with pytest.raises(ValueError, match="contact = 0.2 is not allowed"):
        lab.simulate(dip, lqr, None, t_final=0.01, contact=0.2)
    monkeypatch.setitem(engines.ENGINES, "ghost", "lab.sim.engines.no_such_module")
    ghost = dataclasses.replace(dip, engines=("ghost",))
    with pytest.raises(ValueError, match="engine = 'ghost' is not available"):
        lab.simulate(ghost, lqr, None, t_final=0.01, engine="ghost")


def test_bad_timing_is_refused_before_any_engine_runs(fake):
    model, seen, _ = fake
    with pytest.raises(ValueError, match=r"period_s = 0.00015 is not allowed with dt"):
        lab.simulate(model, Hold(model, 1.5e-4), None, t_final=0.01, engine="fake")
    with pytest.raises(ValueError, match="whole number of simulation steps"):
        lab.simulate(model, Hold(model), None, t_final=0.1, engine="fake", latency=1.5e-4)
    assert seen == []


@pytest.mark.parametrize(
    "kwargs",
    [
        {},  # continuous: the compiled rollout
        {"sampled": True},  # the sampled loop
        {"sensing": lab.Sensing(noise_q_rad=1e-4)},  # the imperfect path
    ],
)
def test_the_lab_engine_names_itself(dip, lqr, kwargs):
    ctrl = Hold(dip) if kwargs.pop("sampled", False) else lqr
    tr = lab.simulate(dip, ctrl, None, t_final=0.05, **kwargs)
    assert tr.meta["engine"] == "lab"


def test_trajectory_is_one_type_under_its_old_names():
    from lab.sim import simulate as sim
    from lab.sim import trajectory

    assert lab.Trajectory is sim.Trajectory is trajectory.Trajectory


def test_frame_columns_serve_a_result_without_com_or_info():
    t = np.linspace(0.0, 1.0, 5)
    q, v, tau = np.ones((5, 2)), 2 * np.ones((5, 2)), 3 * np.ones((5, 2))
    cols = frame_columns(t, q, v, tau, t, t, t, every=2)
    assert list(cols) == [
        "t_s", "q0_rad", "q1_rad", "v0_radps", "v1_radps", "tau0_Nm", "tau1_Nm",
        "cop_m", "f_normal_N", "f_tangent_N",
    ]  # fmt: skip
    np.testing.assert_array_equal(pd.DataFrame(cols)["t_s"], [0.0, 0.5, 1.0])


# --- lab.sim.sampling ---------------------------------------------------------------


@pytest.mark.parametrize(
    "n_steps, record_dt, period_steps, want",
    [
        (50000, 1e-3, 0, 10),  # 1 ms at 0.1 ms steps
        (50000, 7e-4, 0, 5),  # 7 steps does not divide 50000: the largest divisor below
        (50000, 1e-3, 25, 5),  # must also divide the 25-step period
        (6, 1e-2, 0, 6),  # never more than the trial
    ],
)
def test_record_stride_is_the_largest_divisor_below_the_asked_interval(
    n_steps, record_dt, period_steps, want
):
    assert sampling.record_stride(n_steps, 1e-4, record_dt, period_steps) == want


def test_control_steps_refuses_a_period_that_is_no_whole_number_of_steps():
    assert sampling.control_steps(1e-2, 1e-4) == 100
    with pytest.raises(ValueError, match="control_period_s = 5e-05 is not allowed"):
        sampling.control_steps(5e-5, 1e-4, "control_period_s")


def test_timing_queues_a_sampled_latency_and_delays_a_continuous_measurement(dip, lqr):
    ideal = (lab.Sensing(), lab.Actuation())
    x0 = np.array([0.05, -0.02, 0.0, 0.0])
    tm = sampling.timing(dip, Hold(dip, 0.01), x0, 1e-4, 0.015, *ideal)
    assert (tm.period_s, tm.n_sub, tm.latency_s) == (0.01, 100, 0.015)
    assert (tm.queue.delay, tm.queue.offset) == (1, 50)  # 1.5 periods of 100 steps
    np.testing.assert_array_equal(tm.queue.hold, dip.bias(x0[:2], np.zeros(2)))  # N(q0, 0)
    assert tm.queue.piece_steps(100) == 50 and sampling.LatencyQueue().piece_steps(100) == 100
    tm = sampling.timing(dip, lqr, x0, 1e-4, "one_period", *ideal)
    assert tm.period_s == 1e-3 and tm.sensing.delay_s == 1e-3  # into the delay line
    assert tm.queue.hold is None and tm.queue.delay == 0


def test_hold_info_holds_each_sample_over_its_period():
    infos = [{"a": 1.0}, {"a": 2.0, "b": 5.0}, {"a": 3.0}]
    out = sampling.hold_info(infos, n_rec=6, k=2, n_sub=4)  # two records per period
    assert list(out) == ["a", "b"]
    np.testing.assert_array_equal(out["a"], [1, 1, 2, 2, 3, 3, 3])  # the last one holds
    np.testing.assert_array_equal(out["b"], [np.nan, np.nan, 5, 5, np.nan, np.nan, np.nan])


@pytest.mark.parametrize("delay, offset", [(0, 0), (1, 0), (0, 3), (2, 1)])
def test_sample_loop_applies_each_command_one_latency_later(delay, offset):
    """A toy engine (x' = u, exact) through the loop: the command of the sample at step
    ``k0`` is its own ``k0``; it must act from step ``k0 + delay * n_sub + offset``
    for one period, the hold before the first one arrives."""
    n_sub, n_steps = 4, 24
    hold = np.array([-1.0])

    def roll(xs, y, u, a, b, p):
        steps = np.arange(1, b - a + 1)
        return xs[:, None] + u[:, None] * steps, np.zeros((4, b - a))

    def command(k0, y):
        return np.array([float(k0)]), {}

    X, Y, U, mon, infos, stopped = sampling.sample_loop(
        np.zeros(1), n_steps, n_sub, 1, 1, 1, np.zeros((1, n_steps)), None, roll,
        lambda x: x, command, sampling.LatencyQueue(delay, offset, hold), None,
    )  # fmt: skip
    lag = delay * n_sub + offset
    want = [max((k0 for k0 in range(0, s + 1, n_sub) if k0 + lag <= s), default=-1.0)
            for s in range(n_steps)]  # fmt: skip
    np.testing.assert_array_equal(U[0, :n_steps], want)
    np.testing.assert_array_equal(X[0], np.concatenate([[0.0], np.cumsum(want)]))
    assert len(infos) == n_steps // n_sub and stopped is None


def test_commander_and_stopper_serve_any_engine(dip):
    command = sampling.commander(Hold(dip), 1e-4)
    u, info = command(250, np.zeros(4))
    np.testing.assert_array_equal(u, np.zeros(2))
    assert info == {"t_sample_s": 0.025}
    assert sampling.stopper(None, 2, 10, 1e-4) is None
    stop = sampling.stopper(lab.FailureCriteria(), 2, 10, 1e-4)
    X = np.zeros((4, 3))
    mon = np.array([[-0.01, -0.01], [0.01, 0.5], [600.0, 600.0], [0.0, 0.0]])
    assert not stop(X, mon, 0, 1) and stop(X, mon, 0, 2)  # the CoP leaves the foot
