"""controllers.copr_hip: copr with its reference torque allocated at the foot's edge and
a joint-range guard.

Oracles: the paper's copr itself where the variant must not differ (small pushes);
Eq. (5), the CM acceleration (a finite difference of the CM velocity along the
model's forward dynamics) and the ground forces (the model's ``grf``) recomputed for
the allocated torque; a double integrator under the guard, integrated by scipy,
against the stopping-distance bound it is built on; and the simulator's own failure
criteria (fall, slip) against copr at impulses above the paper's 23 N s.
"""

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import controllers
import lab


@pytest.fixture(scope="module")
def hip(dip):
    return controllers.make("copr_hip", dip)


def numeric(t):
    return {k: np.array(v, dtype=float).ravel() for k, v in t.items()}


def pushed_state(dip, impulse_Ns):
    """The state just after an impulse at the torso middle (the simulator's own)."""
    tr = lab.simulate(dip, controllers.make("lqr", dip), lab.Impulse(impulse_Ns), t_final=1e-3)
    return np.concatenate([tr.q[0], tr.v[0]])


def cm_acceleration(dip, q, v, tau, h=1e-6):
    """x_CM'' by a central difference of the CM velocity along the forward dynamics."""
    a = np.array(dip.fn.forward_dynamics(q, v, tau, np.zeros(2))).ravel()

    def dcom(s):
        return float(dip.fn.com(q + s * v + 0.5 * s * s * a, v + s * a)[1][0])

    return (dcom(h) - dcom(-h)) / (2 * h)


def test_is_copr_while_the_cop_stays_inside_the_foot(dip, copr, hip):
    """A 2 N s push never clamps copr's CoP (test_copr) and never nears the hip's
    range: the variant changes nothing, to round-off."""
    a = lab.simulate(dip, copr, lab.Impulse(2.0), t_final=2.0)
    b = lab.simulate(dip, hip, lab.Impulse(2.0), t_final=2.0)
    assert np.abs(a.info["cop_star_m"]).max() < 0.099  # the precondition
    # round-off only: the identity projections change tau_d by ~1e-13 relative per step;
    # over 2e4 stable steps that stays far below 1e-9 rad, and 1e-6 N m of ~100 N m
    np.testing.assert_allclose(b.q, a.q, atol=1e-9)
    np.testing.assert_allclose(b.tau, a.tau, atol=1e-6)


@pytest.mark.parametrize("impulse_Ns", [15.0, 24.0])
def test_at_the_edge_the_cop_is_on_the_edge_and_the_cm_acceleration_is_kept(dip, impulse_Ns):
    """Step 1 alone (no guard): with CoP* outside the foot, the reference torque puts
    the CoP of Eq. (5) exactly on the edge and keeps the CM acceleration that Eq. (6)'s
    tau_d asked for, which copr's clamp loses."""
    alloc = controllers.make("copr_hip", dip, k_guard=0.0)
    paper = controllers.make("copr", dip)
    x = pushed_state(dip, impulse_Ns)
    z = np.zeros(2)
    t, t0 = numeric(alloc.terms(ca.DM(x), ca.DM(z))), numeric(paper.terms(ca.DM(x), ca.DM(z)))
    assert t0["cop_star"][0] > 0.1  # CoP* beyond the toe: copr clamps here
    q, v = x[:2], x[2:]
    cop = float(dip.fn.cop(q, v, t["tau_d"]))
    assert cop == pytest.approx(0.1, abs=1e-9)  # a 2x2 linear solve: round-off only
    wanted = cm_acceleration(dip, q, v, t0["tau_d"])
    # the central difference: O(h^2) ~ 1e-12 truncation, eps |dx_CM| / h ~ 1e-10 m/s^2
    # round-off; 1e-5 relative leaves room for the forward dynamics' own solve
    assert cm_acceleration(dip, q, v, t["tau_d"]) == pytest.approx(wanted, rel=1e-5, abs=1e-6)
    # copr's own torque, once its CoP reaches the edge with the ankle alone, does not
    lost = t0["tau_d"].copy()
    lo, hi = (float(b) for b in dip.fn.ankle_range(q, v, lost, -0.1, 0.1))
    lost[0] = min(max(lost[0], lo), hi)
    # 10 %: far above the difference error, so "lost" is a real loss, not round-off
    assert abs(cm_acceleration(dip, q, v, lost) - wanted) > 0.1 * abs(wanted)


def test_guard_stops_a_joint_short_of_its_range(hip):
    """Step 2 on a double integrator q'' = guard(q, q', a_req), a_req far beyond any
    brake: the joint must come to rest before theta, whatever speed it starts with,
    and while far from theta it follows a_req untouched."""
    th, b = hip.theta_rad, hip.brake_radps2
    assert float(hip.guard_accel(0.0, 0.0, 3.0)) == 3.0  # far away: untouched

    def rhs(_, y):
        return [y[1], float(hip.guard_accel(y[0], y[1], 500.0))]

    for v0 in (1.0, 5.0, np.sqrt(2 * b * th)):  # the last one is exactly on the bound
        sol = solve_ivp(rhs, (0, 3.0), [0.0, v0], max_step=1e-3, rtol=1e-8, atol=1e-10)
        # analytically it parks brake / (2 k_guard^2) = 4e-3 rad short of theta; 1e-3
        # beyond theta allows for the integrator at rtol 1e-8 and then some
        assert sol.y[0].max() < th + 1e-3, v0
        assert abs(sol.y[1, -1]) < 1e-2  # parked: the rate decays as e^(-k t), k = 50/s


def test_recovers_above_the_papers_23Ns_where_copr_falls(dip, copr, hip):
    """Fig. 6's push at 24.5 N s (above the paper's 23 N s for CoPR): copr folds past
    pi/2; the variant parks the hip inside its range and comes back to rest."""
    push = lab.Impulse(24.5)
    a = lab.simulate(dip, copr, push)
    b = lab.simulate(dip, hip, push)
    assert a.failure == "fall"
    assert b.recovered, b.failure_detail
    # parked at theta = pi/2 - 0.05; 0.04 rad of room for the closed loop's torque lag
    assert np.abs(b.q[:, 1]).max() < np.pi / 2 - 0.01
    assert np.abs(b.cop).max() <= 0.1 + 1e-3  # the failure rule's 1 mm (lab.core.failure)
    assert np.abs(b.tau[:, 1]).max() < hip.torque_limit_Nm


def test_with_friction_the_reference_stays_in_the_cone(dip):
    """Step 3 at a pushed state where the friction-blind torque needs |f_t| / F above
    0.95: with friction = 1 the reference torque's ground forces, from the model's own
    forward dynamics (``grf``), lie on the 0.95 cone and its CoP on the edge."""
    x = pushed_state(dip, 24.0)
    q, v, z = x[:2], x[2:], np.zeros(2)
    found = []
    for kw in ({}, {"friction": 1.0}):
        tau = numeric(controllers.make("copr_hip", dip, **kw).terms(ca.DM(x), ca.DM(z)))["tau_d"]
        f_x, f_z = (float(f) for f in dip.fn.grf(q, v, tau, np.zeros(2), np.zeros(2)))
        found.append((abs(f_x) / f_z, float(dip.fn.cop(q, v, tau))))
    (blind, _), (aware, cop) = found
    assert blind > 0.95  # the precondition: the blind allocation leaves the cone
    assert aware == pytest.approx(0.95, rel=1e-9)  # linear solves: round-off only
    assert cop == pytest.approx(0.1, abs=1e-9)


def test_with_friction_it_recovers_where_copr_and_the_blind_variant_slip(dip, copr):
    """On ground with friction 1 (the simulator's "slip" rule), 24 N s: copr fails,
    the friction-blind copr_hip slips, the friction-aware one recovers inside the cone."""
    crit = lab.FailureCriteria(friction=1.0)
    push = lab.Impulse(24.0)
    a = lab.simulate(dip, copr, push, criteria=crit)
    blind = lab.simulate(dip, controllers.make("copr_hip", dip), push, criteria=crit)
    aware = lab.simulate(dip, controllers.make("copr_hip", dip, friction=1.0), push, criteria=crit)
    assert not a.recovered
    assert blind.failure == "slip"
    assert aware.recovered, aware.failure_detail
    assert np.max(np.abs(aware.f_tangent) / aware.f_normal) <= 1.0


def test_three_links(dip):
    """Table III's biped, upright (copr and the variant take any chain): the guard
    rows and the CoP row make a square system there.  After a 10 N s push every joint
    stays inside the guard's range and the biped comes back to rest."""
    biped = lab.planar_biped()
    tr = lab.simulate(biped, controllers.make("copr_hip", biped), lab.Impulse(10.0))
    assert tr.recovered, tr.failure_detail
    assert np.abs(tr.q[:, 1:]).max() < np.pi / 2 - 0.05  # theta itself: no overshoot
    assert np.abs(tr.cop).max() <= 0.1 + 1e-3  # the failure rule's 1 mm (lab.core.failure)


def test_parameters_are_copr_s_plus_its_own(dip):
    params = controllers.parameters("copr_hip")
    assert set(controllers.parameters("copr")) < set(params)
    assert params["k_CoP"] == 100.0  # Table I, inherited
    ctrl = controllers.make("copr_hip", dip, k_CoP=50.0, brake_radps2=10.0)
    assert ctrl.k_CoP == 50.0 and ctrl.brake_radps2 == 10.0


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"brake_radps2": 0.0}, r"brake_radps2 = 0\.0 .*> 0"),
        ({"k_guard": -1.0}, r"k_guard = -1\.0 .*>= 0"),
        ({"joint_margin_rad": 2.0}, r"max_joint_rad .* joint_margin_rad = 2\.0"),
        ({"k_CoP": -5.0}, r"k_CoP = -5\.0"),
        ({"friction": 0.0}, r"friction = 0\.0 .*None or > 0"),
        ({"friction_margin": 1.0}, r"friction_margin = 1\.0 .*\[0, 1\)"),
        ({"kguard": 1.0}, r"unknown parameter\(s\) \['kguard'\].*allowed: .*k_CoP.*k_guard"),
    ],
)
def test_bad_parameters_are_named(dip, kw, match):
    with pytest.raises(ValueError, match=match):
        controllers.make("copr_hip", dip, **kw)
