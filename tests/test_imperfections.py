"""lab.sim.imperfections through lab.simulate: each imperfection does what it says, and
none of them at all changes nothing."""

import importlib
import math

import numpy as np
import pytest

import controllers
import lab
from controllers.base import Command
from lab.sim.imperfections import Actuation, Sensing, perturbed


class Constant:
    """A sampled controller commanding a fixed torque: isolates the actuator."""

    kind = "sampled"

    def __init__(self, model, u, period_s=1e-3):
        self.model, self.u, self.period_s = model, np.asarray(u, float), period_s

    def reset(self, x0):
        pass

    def control(self, t, x):
        return Command(u=self.u)


def test_no_imperfection_is_the_ideal_trial_exactly(dip, copr):
    ideal = lab.simulate(dip, copr, lab.Impulse(17.0))
    same = lab.simulate(dip, copr, lab.Impulse(17.0), sensing=Sensing(), actuation=Actuation())
    np.testing.assert_array_equal(ideal.q, same.q)
    np.testing.assert_array_equal(ideal.tau, same.tau)


def test_sampling_at_the_step_approaches_the_ideal_loop(dip, lqr):
    """The imperfect path at a 0.1 ms control period holds the measurement for one
    step: a delay of dt/2 (see test_simulate's sampled-vs-continuous test)."""
    dt = 1e-4
    ideal = lab.simulate(dip, lqr, lab.Impulse(5.0), t_final=1.0)
    held = lab.simulate(
        dip, lqr, lab.Impulse(5.0), t_final=1.0, actuation=Actuation(control_period_s=dt)
    )
    A, B = dip.linearize()
    lam = np.abs(np.linalg.eigvals(A - B @ lqr.K)).max()
    np.testing.assert_allclose(held.q, ideal.q, atol=2 * (dt / 2) * lam * np.abs(ideal.q).max())


def test_delayed_measurement_is_the_true_state_shifted(dip, copr):
    d = 0.005  # 5 control periods of 1 ms
    tr = lab.simulate(dip, copr, lab.Impulse(10.0), t_final=1.0, sensing=Sensing(delay_s=d))
    nd = 5
    y = np.column_stack([tr.info[f"y{i}"] for i in range(4)])
    np.testing.assert_array_equal(y[nd:-1], tr.x[: -1 - nd])  # exactly, sample by sample
    np.testing.assert_array_equal(y[:nd], np.zeros((nd, 4)))  # it stood still before
    assert tr.recovered


def test_noise_has_the_stated_spread_and_is_seeded(dip, copr):
    s = Sensing(noise_q_rad=2e-3, noise_v_radps=3e-2, seed=4)
    a = lab.simulate(dip, copr, None, t_final=5.0, sensing=s)
    b = lab.simulate(dip, copr, None, t_final=5.0, sensing=s)
    c = lab.simulate(dip, copr, None, t_final=5.0, sensing=Sensing(2e-3, 3e-2, seed=5))
    np.testing.assert_array_equal(a.info["y0"], b.info["y0"])
    assert not np.array_equal(a.info["y0"], c.info["y0"])
    for i, sd in ((0, 2e-3), (1, 2e-3), (2, 3e-2), (3, 3e-2)):
        err = (a.info[f"y{i}"] - a.x[:, i])[:-1]  # the last record repeats the last sample
        # 5000 samples: the sample std has a relative standard error of 1/sqrt(2n) = 1 %;
        # 5 % is five standard errors.  The mean is within 5 sd/sqrt(n).
        assert np.std(err) == pytest.approx(sd, rel=0.05)
        assert abs(np.mean(err)) < 5 * sd / math.sqrt(len(err))


def test_finite_difference_velocity(dip, copr):
    tr = lab.simulate(
        dip, copr, lab.Impulse(8.0), t_final=1.0, sensing=Sensing(velocity="finite_difference")
    )
    T = 1e-3
    q = tr.x[:-1, :2]
    fd = np.diff(q, axis=0, prepend=np.zeros((1, 2))) / T  # stood still before t = 0
    np.testing.assert_allclose(tr.info["y2"][:-1], fd[:, 0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(tr.info["y3"][:-1], fd[:, 1], rtol=1e-12, atol=1e-12)


def test_torque_limit_clamps(dip, copr):
    tr = lab.simulate(dip, copr, lab.Impulse(15.0), actuation=Actuation(torque_limit_Nm=150.0))
    assert np.abs(tr.tau).max() == pytest.approx(150.0)  # reached and never exceeded
    assert np.abs(tr.tau).max() <= 150.0


def test_first_order_lag_step_response(dip):
    """tau_a(t) = u (1 - exp(-t / T)) for a constant command from rest."""
    u = np.array([5.0, -3.0])
    lag = 0.02
    tr = lab.simulate(dip, Constant(dip, u), None, t_final=0.1, actuation=Actuation(lag_s=lag))
    expect = np.outer(1 - np.exp(-tr.t / lag), u)
    # RK4 at dt = 1e-4 on a 20 ms time constant: error ~ (dt/T)^4, far below 1e-9
    np.testing.assert_allclose(tr.tau, expect, atol=1e-9)


def test_rate_limit_bounds_the_torque_rate(dip):
    u = np.array([50.0, 0.0])
    act = Actuation(lag_s=1e-3, torque_rate_limit_Nmps=1000.0)
    tr = lab.simulate(dip, Constant(dip, u), None, t_final=0.1, actuation=act)
    # rate-limited ramp at 1000 N m/s until within lag * rate = 1 N m of the command
    k = int(round(0.03 / 1e-3))
    assert tr.tau[k, 0] == pytest.approx(1000.0 * 0.03, rel=1e-9)
    assert np.diff(tr.tau[:, 0]).max() <= 1000.0 * 1e-3 * (1 + 1e-9)


def test_perturbed_plant_has_the_stated_parameters():
    nominal = lab.double_pendulum().params
    p = perturbed(nominal, mass=(0.1, -0.2), length=0.05, com=-0.1)
    assert [lk.mass_kg for lk in p.links] == pytest.approx([38.5, 28.0])
    assert [lk.length_m for lk in p.links] == pytest.approx([1.05, 1.05])
    assert [lk.com_frac for lk in p.links] == pytest.approx([0.45, 0.45])
    # a uniform rod stays a uniform rod
    assert p.links[0].inertia == pytest.approx(38.5 * 1.05**2 / 12)
    draws = [perturbed(nominal, mass=0.2, seed=s) for s in range(20)]
    masses = np.array([[lk.mass_kg for lk in d.links] for d in draws])
    assert np.all(np.abs(masses / 35.0 - 1) <= 0.2)
    assert perturbed(nominal, mass=0.2, seed=3) == perturbed(nominal, mass=0.2, seed=3)
    assert len({tuple(m) for m in masses}) == 20


def test_mismatch_controller_designed_on_nominal(dip):
    """The controller is built on the nominal model; the plant differs.  A 20 %
    heavier torso still balances a small push under copr."""
    plant = lab.build_model(perturbed(dip.params, mass=(0.0, 0.2)))
    ctrl = controllers.make("copr", dip)
    tr = lab.simulate(plant, ctrl, lab.Impulse(5.0))
    assert plant.total_mass_kg == pytest.approx(77.0)
    assert tr.recovered
    assert not np.array_equal(tr.q, lab.simulate(dip, ctrl, lab.Impulse(5.0)).q)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: Sensing(noise_q_rad=-1.0), "noise_q_rad = -1.0"),
        (lambda: Sensing(velocity="kalman"), "velocity = 'kalman'"),
        (lambda: Sensing(seed=-2), "seed = -2"),
        (lambda: Actuation(torque_limit_Nm=0.0), "torque_limit_Nm = 0.0"),
        (lambda: Actuation(torque_rate_limit_Nmps=100.0), "needs lag_s > 0"),
        (lambda: Actuation(control_period_s=0.0), "control_period_s = 0.0"),
        (lambda: perturbed(lab.double_pendulum().params, mass=1.5), "mass = 1.5"),
        (lambda: perturbed(lab.double_pendulum().params, com=(0.1, 0.2, 0.3)), "com = "),
    ],
)
def test_bad_imperfections(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_delay_must_be_whole_periods(dip, copr):
    with pytest.raises(ValueError, match="delay_s = 0.0025"):
        lab.simulate(dip, copr, None, sensing=Sensing(delay_s=0.0025))


@pytest.mark.parametrize(
    "sensing, actuation, push",
    [
        (
            Sensing(noise_q_rad=1e-3, noise_v_radps=1e-2, seed=3, delay_s=0.004),
            Actuation(lag_s=0.005, torque_rate_limit_Nmps=5000.0, torque_limit_Nm=400.0),
            lab.Impulse(12.0),
        ),
        (
            Sensing(velocity="finite_difference", noise_q_rad=1e-4),
            Actuation(control_period_s=2e-3),
            lab.Impulse(8.0, t=0.0105),
        ),
        (Sensing(delay_s=0.01), None, lab.Push(100.0, 0.1)),
    ],
)
def test_compiled_measurement_equals_the_python_loop(
    dip, copr, monkeypatch, sensing, actuation, push
):
    """Two implementations of the imperfect trial: the compiled one (delay line and
    noise inside a CasADi rollout) and the Python loop over control samples."""
    sim = importlib.import_module("lab.sim.engines.lab")  # the lab engine's module
    fast = lab.simulate(dip, copr, push, t_final=2.0, sensing=sensing, actuation=actuation)
    monkeypatch.setattr(sim, "COMPILED_MEASUREMENT", False)
    slow = lab.simulate(dip, copr, push, t_final=2.0, sensing=sensing, actuation=actuation)
    # the same arithmetic in the same order: equal to the last bit
    np.testing.assert_array_equal(fast.x, slow.x)
    np.testing.assert_array_equal(fast.tau, slow.tau)
    for key in fast.monitor:
        np.testing.assert_array_equal(fast.monitor[key], slow.monitor[key])
    assert fast.info.keys() == slow.info.keys()
    for key in fast.info:
        np.testing.assert_array_equal(fast.info[key], slow.info[key])
