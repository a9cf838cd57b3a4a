"""controllers.copr, the CoP regulator (Eqs. 2-10); the LQR and the ankle saturation have
their own files (tests/test_lqr.py, tests/test_saturation.py)."""

import casadi as ca
import numpy as np
import pytest

import controllers
import lab

RNG = np.random.default_rng(11)


@pytest.fixture(scope="module")
def fig5(dip, copr):
    """Fig. 5: the response to a 23 Ns impulse at the middle of the torso."""
    return lab.simulate(dip, copr, lab.Impulse(23.0))


def numeric(t):
    return {k: np.array(v, dtype=float).ravel() for k, v in t.items()}


def random_states(k=8):
    for _ in range(k):
        x = np.concatenate([RNG.uniform(-0.4, 0.4, 2), RNG.uniform(-1.5, 1.5, 2)])
        yield ca.DM(x), ca.DM(RNG.normal(0, 60, 2))


def test_copr_survives_the_papers_23Ns_push(fig5):
    """Fig. 5 and Section III.A: CoPR rejects a 23 Ns impulse, the CoP in the foot."""
    assert fig5.recovered, fig5.failure_detail
    assert np.abs(fig5.cop).max() <= 0.1 + 1e-3


def test_copr_bends_at_the_hip(fig5):
    """Figs. 7-8: 'our controller bends at the hip to recover' (the hip strategy):
    the hip deflects more than the ankle."""
    peak = np.abs(fig5.q).max(axis=0)
    assert peak[1] > 2 * peak[0]


def test_commanded_cop_never_leaves_the_foot(fig5):
    cop_des = fig5.info["cop_des_m"]
    assert cop_des.min() >= -0.1 and cop_des.max() <= 0.1
    assert np.abs(fig5.info["cop_star_m"]).max() > 0.1  # the clamp was really used


def test_posture_control_lies_in_the_null_space_of_E(copr):
    """Eq. (10) changes nothing in Eq. (8): E u_posture = 0."""
    for x, z in random_states():
        t = numeric(copr.terms(x, z))
        scale = np.linalg.norm(t["E"]) * np.linalg.norm(t["u_posture"])
        assert abs(t["E"] @ t["u_posture"]) <= 1e-12 * scale  # rounding only


def test_cop_control_gives_the_first_order_cop_response(copr):
    """Eqs. (8)-(9): D + E u = -k_CoP (x_CoP - x_CoP^d), whatever u_posture is."""
    for x, z in random_states():
        t = numeric(copr.terms(x, z))
        rate = t["D"][0] + t["E"] @ t["u"]
        target = -copr.k_CoP * (t["cop"][0] - t["cop_des"][0])
        assert rate == pytest.approx(target, rel=1e-9, abs=1e-12)


def test_simulated_cop_follows_its_desired_value(dip, copr):
    """The same law seen in the closed loop: away from the foot's edges, the
    recorded CoP obeys dx/dt = -k_CoP (x - x^d)."""
    tr = lab.simulate(dip, copr, lab.Impulse(2.0), t_final=1.0)
    assert np.abs(tr.info["cop_star_m"]).max() < 0.099  # never clamped
    h = tr.t[1] - tr.t[0]
    rate = (tr.cop[2:] - tr.cop[:-2]) / (2 * h)
    target = -copr.k_CoP * (tr.cop[1:-1] - tr.info["cop_des_m"][1:-1])
    # central differences on the 1 ms record of a signal whose fastest time scale is
    # 1/k_CoP = 10 ms: truncation ~ (h k)^2 / 6 ~ 0.2 % of the peak rate; allow 1 %.
    assert np.abs(rate - target)[5:].max() <= 1e-2 * np.abs(target).max()


def test_torque_is_continuous_through_the_impulse(dip, copr):
    """Integral control (Eq. 7): the torque is a state and cannot jump at the push,
    whereas Eq. (2)'s LQR torque jumps by K dv at once."""
    c = lab.simulate(dip, copr, lab.Impulse(10.0), t_final=0.5)
    lqr = lab.simulate(dip, controllers.make("lqr", dip), lab.Impulse(10.0), t_final=0.5)
    np.testing.assert_array_equal(c.tau[0], [0.0, 0.0])
    # the LQR torque right after the push: -K [0; M^-1 J^T p], from the model's M and J
    J = dip.point(np.zeros(2), -1, 0.5)["J"][0]
    dv = np.linalg.solve(dip.mass_matrix(np.zeros(2)), J * 10.0)
    lqr_gain = controllers.make("lqr", dip).K
    np.testing.assert_allclose(lqr.tau[0], -lqr_gain @ np.r_[0.0, 0.0, dv], rtol=1e-12)
    assert np.abs(lqr.tau[0]).max() > 50.0
    # torque steps between 1 ms samples stay bounded by max|u| * 1 ms
    steps = np.abs(np.diff(c.tau, axis=0)).max(axis=0)
    u_max = np.abs(np.column_stack([c.info["u0_Nmps"], c.info["u1_Nmps"]])).max(axis=0)
    assert np.all(steps <= u_max * 1e-3 * 1.01)


@pytest.mark.parametrize("reading", ["least_norm", "printed"])
def test_both_eq4_readings_give_the_desired_cm_acceleration(dip, reading):
    """Eq. (3) under tau_CM of Eq. (4), either reading: x_CM'' = -k_p e - k_d x_CM'."""
    c = controllers.make("copr", dip, cm_reading=reading, k_CMp=400.0, k_CMd=50.0)
    # isolate tau_CM: zero LQR gain
    c.K = np.zeros_like(c.K)
    for x, _ in random_states(4):
        xv = np.array(x).ravel()
        q, v = xv[:2], xv[2:]
        tau_cm = np.array(c.reference_torque(ca.DM(q), ca.DM(v), x)).ravel()
        a = dip.forward_dynamics(q, v, tau_cm)
        jac = dip.com_jacobians(q, v)
        xdd = jac["dJx_v"] + jac["Jx"] @ a
        want = -400.0 * jac["com"][0] - 50.0 * (jac["Jx"] @ v)
        assert xdd == pytest.approx(want, rel=1e-9, abs=1e-9)


def test_printed_eq4_reading_collapses_where_least_norm_survives(dip):
    """An independent implementation measured the printed reading failing at ~1.5 Ns
    and the least-norm one surviving 22-25 Ns; the default reproduces the
    paper."""
    printed = controllers.make("copr", dip, cm_reading="printed")
    assert not lab.simulate(dip, printed, lab.Impulse(5.0)).recovered
    assert lab.simulate(dip, controllers.make("copr", dip), lab.Impulse(20.0)).recovered


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(cm_reading="pinv"), "cm_reading = 'pinv'"),
        (dict(cop_star="x"), "cop_star = 'x'"),
        (dict(k_CoP=-1.0), "k_CoP = -1.0"),
        (dict(K_tau=(1.0,)), "K_tau"),
        (dict(foot_m=(0.1, -0.1)), "foot_m"),
        (dict(Q=(1, 2)), "Q = "),
    ],
)
def test_bad_copr_parameters(dip, kwargs, match):
    with pytest.raises(ValueError, match=match):
        controllers.make("copr", dip, **kwargs)
