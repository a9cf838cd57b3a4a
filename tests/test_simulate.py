"""lab.simulate, lab.core.disturbances and lab.core.failure: physics that must hold whatever
the controller, checked against analysis."""

import math

import casadi as ca
import numpy as np
import pytest

import controllers
import lab
from controllers.base import Command, Law
from lab.core.failure import FailureCriteria


class Passive:
    """Zero torque at every joint: the unforced chain (energy must be conserved)."""

    kind = "continuous"
    nz = 0

    def __init__(self, model):
        self.model = model

    def initial_state(self, x0):
        return np.zeros(0)

    def law(self, x, z):
        return Law(tau=ca.DM.zeros(self.model.nq), zdot=ca.DM.zeros(0, 1))


class SampledLQR:
    """The continuous LQR's law, sampled: an independent path through the simulator."""

    kind = "sampled"

    def __init__(self, model, period_s):
        self.model = model
        self.period_s = period_s
        self.K = controllers.make("lqr", model).K

    def reset(self, x0):
        pass

    def control(self, t, x):
        return Command(u=-self.K @ x, info={"t_sample_s": t})


def energy_drift(model, dt):
    x0 = np.array([0.1, -0.2, 0.0, 0.0])
    tr = lab.simulate(model, Passive(model), None, t_final=0.6, dt=dt, x0=x0, record_dt=dt)
    E = np.array([model.energy(q, v) for q, v in zip(tr.q, tr.v)])
    return np.abs(E - E[0]).max(), tr


def test_passive_energy_conserved_with_rk4_order(dip):
    """Unforced, the chain conserves T + V; RK4's energy error scales as dt^4."""
    coarse, tr = energy_drift(dip, 4e-3)
    fine, _ = energy_drift(dip, 2e-3)
    assert np.abs(tr.q[-1]).max() > 0.3  # it really fell: the test exercised motion
    # halving dt divides a 4th-order method's global error by 2^4 = 16; we allow
    # 10 to 22 for the higher-order terms still present at these step sizes.
    assert 10 < coarse / fine < 22
    # At the default dt = 1e-4 the drift is then below (1e-4/2e-3)^4 * fine.
    assert fine < 1e-2  # [J], over ~700 J of potential energy


def link_state(model, q, v):
    """Positions, velocities, absolute angular rates of each link centre: numpy only."""
    out = []
    base = np.zeros(2)
    base_v = np.zeros(2)
    phi = phid = 0.0
    for i, link in enumerate(model.params.links):
        phi += q[i]
        phid += v[i]
        axis = np.array([math.sin(phi), math.cos(phi)])
        daxis = phid * np.array([math.cos(phi), -math.sin(phi)])
        c = base + link.com_frac * link.length_m * axis
        cv = base_v + link.com_frac * link.length_m * daxis
        out.append((link, c, cv, phid))
        base = base + link.length_m * axis
        base_v = base_v + link.length_m * daxis
    return out


def angular_momentum_about_ankle(model, q, v):
    """H = sum m (r x r') + I phi'.  Sign: positive in the sense of q (toward +x at
    the top), i.e. H = sum m (z x' - x z') + I phi'."""
    H = 0.0
    for link, c, cv, phid in link_state(model, q, v):
        H += link.mass_kg * (c[1] * cv[0] - c[0] * cv[1]) + link.inertia * phid
    return H


@pytest.mark.parametrize("q0", [(0.0, 0.0), (0.15, -0.3)])
def test_impulse_changes_angular_momentum_about_ankle_by_p_times_height(dip, q0):
    """The ankle's impulsive reaction has no moment about the ankle and the torques
    are finite, so Delta H = p * z_contact exactly."""
    q = np.array(q0)
    v = np.array([0.2, -0.1])
    p = 12.0
    x0 = np.concatenate([q, v])
    tr = lab.simulate(dip, Passive(dip), lab.Impulse(p), t_final=1e-4, dt=1e-4, x0=x0)
    # the recorded state after one step includes one RK4 step of gravity: compare
    # the jump itself, through the plant's own jump Function
    from lab.sim import rollout

    _, jump, _ = rollout.plant(dip, 1e-4, 1)
    x_plus = np.array(jump(x0, [p], np.array([[0.0], [1.0]]), [0.5])).ravel()
    z_contact = dip.point(q, -1, 0.5)["p"][1]
    dH = angular_momentum_about_ankle(dip, q, x_plus[2:]) - angular_momentum_about_ankle(dip, q, v)
    assert dH == pytest.approx(p * z_contact, rel=1e-12)
    # and the work-energy theorem for an impulse: dT = p (x'_before + x'_after) / 2
    xd_before = dip.point(q, -1, 0.5, v=v)["dp"][0]
    xd_after = dip.point(q, -1, 0.5, v=x_plus[2:])["dp"][0]
    dT = dip.energy(q, x_plus[2:]) - dip.energy(q, v)
    assert dT == pytest.approx(p * 0.5 * (xd_before + xd_after), rel=1e-12)
    assert tr.q.shape == (2, 2)


def test_impulse_on_pinned_rod_shares_momentum_with_the_ground():
    """Horizontal momentum does not change by p: the pinned ankle pushes back.  For
    a uniform rod pinned at its base and struck at its middle, analysis gives
    omega = p (L/2) / (m L^2 / 3), so m x_cm' = (3/4) p (the ground takes p / 4)."""
    rod = lab.build_model(lab.ChainParams(links=(lab.Link(10.0, 2.0),)))
    from lab.sim import rollout

    _, jump, _ = rollout.plant(rod, 1e-4, 1)
    x_plus = np.array(jump(np.zeros(2), [4.0], np.array([[1.0]]), [0.5])).ravel()
    momentum = 10.0 * rod.com_jacobians(np.zeros(1), x_plus[1:])["Jx"] * x_plus[1]
    assert float(momentum) == pytest.approx(0.75 * 4.0, rel=1e-12)


def test_push_delivers_force_times_duration_even_off_grid():
    push = lab.Push(205.0, 0.1003, t=0.00005)
    force, impulse = push.per_step(2000, 1e-4)
    assert not impulse.any()
    assert force.sum() * 1e-4 == pytest.approx(205.0 * 0.1003, rel=1e-12)


def test_short_push_approaches_the_impulse(dip, copr):
    """A 1 ms push of 10 kN and a 10 Ns impulse differ by O(1 ms) in the response."""
    a = lab.simulate(dip, copr, lab.Impulse(10.0), t_final=1.0)
    b = lab.simulate(dip, copr, lab.Push(10000.0, 0.001), t_final=1.0)
    # After the push the states differ by about the motion during 1 ms at the
    # post-impulse rates (~0.3 rad/s * 1e-3 s / 2): allow 1e-3 rad.
    np.testing.assert_allclose(a.q[-1], b.q[-1], atol=1e-3)


def test_halving_dt_does_not_change_outcomes(dip, lqr, copr):
    for ctrl, p in ((copr, 20.0), (lqr, 10.0), (copr, 30.0)):
        a = lab.simulate(dip, ctrl, lab.Impulse(p), t_final=3.0, dt=1e-4)
        b = lab.simulate(dip, ctrl, lab.Impulse(p), t_final=3.0, dt=5e-5)
        assert (a.failure, a.failure_detail[:3]) == (b.failure, b.failure_detail[:3])
        if a.failure:
            # failure times are resolved to the 1 ms record interval
            assert abs(a.failure_time - b.failure_time) <= 1e-3 + 1e-12
        else:
            np.testing.assert_allclose(a.q, b.q, atol=1e-6)


def test_sampled_and_continuous_paths_agree(dip, lqr):
    """LQR through the sampled path at a 0.1 ms hold equals the continuous law up
    to the zero-order hold, an O(dt) difference in the torque."""
    dt = 1e-4
    cont = lab.simulate(dip, lqr, lab.Impulse(5.0), t_final=1.0, dt=dt)
    samp = lab.simulate(dip, SampledLQR(dip, dt), lab.Impulse(5.0), t_final=1.0, dt=dt)
    assert cont.recovered and samp.recovered
    # A hold acts like a delay of dt/2; over the fastest closed-loop mode |lambda|
    # that shifts the response by about (dt/2) |lambda| of its size.  Twice that:
    A, B = dip.linearize()
    lam = np.abs(np.linalg.eigvals(A - B @ lqr.K)).max()
    tol = 2 * (dt / 2) * lam * np.abs(cont.q).max()
    np.testing.assert_allclose(samp.q, cont.q, atol=tol)
    assert np.abs(samp.q - cont.q).max() > 0  # the paths really are distinct
    assert samp.info["t_sample_s"][10] == pytest.approx(samp.t[10])


def test_simulation_is_deterministic(dip, copr):
    a = lab.simulate(dip, copr, lab.Impulse(17.0))
    b = lab.simulate(dip, copr, lab.Impulse(17.0))
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.tau, b.tau)
    np.testing.assert_array_equal(a.cop, b.cop)


def test_to_frame_is_tidy_with_units(dip, copr):
    tr = lab.simulate(dip, copr, lab.Impulse(5.0), t_final=0.5)
    df = tr.to_frame()
    for col in ("t_s", "q0_rad", "v1_radps", "tau0_Nm", "cop_m", "f_normal_N", "com_x_m"):
        assert col in df
    assert len(df) == len(tr.t) == 501
    assert df["t_s"].iloc[-1] == pytest.approx(0.5)
    assert len(tr.to_frame(every=10)) == 51


def test_failure_criteria_on_constructed_signals():
    t = np.linspace(0, 1, 11)
    q = np.zeros((11, 2))
    v = np.zeros((11, 2))
    mon = {
        "cop_min": np.full(10, -0.05),
        "cop_max": np.full(10, 0.05),
        "f_normal_min": np.full(10, 600.0),
        "slip_max": np.full(10, 0.1),
    }
    crit = FailureCriteria()
    assert crit.evaluate(t, q, v, mon)[0] is None
    m = {**mon, "cop_max": mon["cop_max"].copy()}
    m["cop_max"][4] = 0.1 + 0.5e-3  # within the 1 mm tolerance
    assert crit.evaluate(t, q, v, m)[0] is None
    m["cop_max"][6] = 0.102
    assert crit.evaluate(t, q, v, m)[:2] == ("cop", pytest.approx(0.6))
    m = {**mon, "f_normal_min": mon["f_normal_min"].copy()}
    m["f_normal_min"][3] = -1.0
    assert crit.evaluate(t, q, v, m)[:2] == ("lift", pytest.approx(0.3))
    qf = q.copy()
    qf[8, 1] = 1.7  # beyond pi/2 at the hip
    assert crit.evaluate(t, qf, v, mon)[:2] == ("fall", pytest.approx(0.8))
    qt = q.copy()
    qt[5] = [1.0, 0.8]  # each joint within pi/2, the torso past horizontal
    assert crit.evaluate(t, qt, v, mon)[0] == "fall"
    qr = q.copy()
    qr[-1, 0] = 0.2  # not back at rest
    assert crit.evaluate(t, qr, v, mon)[2] == "not back at upright rest by t_final"
    assert FailureCriteria(friction=0.05).evaluate(t, q, v, mon)[:2] == ("slip", 0.0)


def test_lqr_fails_on_the_cop_at_a_large_push(dip, lqr):
    """Section III.A: the plain LQR 'takes no care' of the foot; at 10 Ns (above the
    ~8.5 Ns it survives here) the CoP leaves the foot in the first instant."""
    tr = lab.simulate(dip, lqr, lab.Impulse(10.0))
    assert tr.failure == "cop"
    assert tr.failure_time < 0.05


def test_slip_detected_when_friction_is_low(dip, copr):
    tr = lab.simulate(dip, copr, lab.Impulse(17.0), criteria=FailureCriteria(friction=0.05))
    assert tr.failure == "slip"
    assert np.nanmax(tr.monitor["slip_max"]) > 0.05


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda m, c: lab.simulate(m, c, None, dt=0.0), "dt = 0.0"),
        (lambda m, c: lab.simulate(m, c, None, dt=-1e-4), "dt = -0.0001"),
        (lambda m, c: lab.simulate(m, c, None, t_final=0.00015), "whole number of steps"),
        (lambda m, c: lab.simulate(m, c, lab.Impulse(1.0, link=5)), r"link = 5"),
        (lambda m, c: lab.simulate(m, c, None, x0=[0, 0, float("nan"), 0]), "x0"),
        (
            lambda m, c: lab.simulate(m, c, None, criteria=FailureCriteria(foot_m=(0.1, -0.1))),
            "foot_m",
        ),
        (lambda m, c: lab.Impulse(float("nan")), "magnitude_Ns"),
        (lambda m, c: lab.Impulse(1.0, at=1.5), "at = 1.5"),
        (lambda m, c: lab.Push(100.0, 0.0), "duration_s = 0.0"),
        (lambda m, c: lab.Push(100.0, 0.1, t=-1.0), "t = -1.0"),
    ],
)
def test_bad_input_names_the_parameter(dip, lqr, call, match):
    with pytest.raises(ValueError, match=match):
        call(dip, lqr)


def test_stop_on_failure_ends_a_sampled_trial_early_and_changes_nothing_before(dip):
    ctrl = SampledLQR(dip, 0.01)
    full = lab.simulate(dip, ctrl, lab.Impulse(10.0))
    stop = lab.simulate(dip, ctrl, lab.Impulse(10.0), stop_on_failure=True)
    assert full.failure == stop.failure == "cop"
    assert stop.failure_time == full.failure_time
    n = int(np.isfinite(stop.q[:, 0]).sum())
    assert n < len(full.t) // 10  # it stopped within the first tenth of the trial
    np.testing.assert_array_equal(stop.q[:n], full.q[:n])
    np.testing.assert_array_equal(stop.cop[: n - 1], full.cop[: n - 1])
    assert np.isnan(stop.q[n:]).all()  # not simulated, and says so
    ok = lab.simulate(dip, ctrl, lab.Impulse(3.0), stop_on_failure=True)
    np.testing.assert_array_equal(ok.q, lab.simulate(dip, ctrl, lab.Impulse(3.0)).q)


def test_the_numeric_ankle_clamp_is_the_symbolic_one_bit_for_bit(dip):
    """``AnkleSaturation.clamp_numeric`` (one compiled Function, evaluated in place)
    against ``clamp`` on numbers (CasADi's virtual machine on Eq. (5)'s range): the
    same doubles on random states and torques, clamped or not."""
    sat = controllers.make("lqr_sat", dip)
    rng = np.random.default_rng(7)
    clamped = 0
    for _ in range(500):
        x = rng.normal(size=4) * [0.3, 0.5, 2.0, 3.0]
        tau = rng.normal(size=2) * 300.0
        ref = np.array(sat.clamp(x, tau)).ravel()
        np.testing.assert_array_equal(sat.clamp_numeric(x, tau), ref)
        clamped += ref[0] != tau[0]
    assert 50 < clamped < 450  # both branches seen
