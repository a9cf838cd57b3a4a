"""controllers.tracking (Section IV, Eqs. 11-15) and studies.model_tracking (Section V).

Oracles: Eq. (12)'s closed form e'' + K_d e' + K_p e = 0, an independent numpy
pseudo-inverse, the impulse-momentum law, Section V's fitting rules, and the bent
legs' static CM offset computed from the models' own CM functions.
"""

import math

import casadi as ca
import numpy as np
import pandas as pd
import pytest

import controllers
import lab
from controllers.copr import CoPRegulator
from controllers.tracking import bent_knee_posture, fitted_model_params, generalized_inverse
from lab.core.params import TABLE_III
from studies import model_tracking as mt

RNG = np.random.default_rng(5)
POINTS = mt.POINTS


@pytest.fixture(scope="module")
def robot():
    return lab.planar_biped()


@pytest.fixture(scope="module")
def x0(robot):
    return bent_knee_posture(robot.params)


@pytest.fixture(scope="module")
def ki0(robot):
    """No CM integrator, no push on the model: the model rests upright, exactly."""
    return controllers.make("tracking", robot, Ki=0.0)


@pytest.fixture(scope="module")
def small_push(robot, ki0, x0):
    return lab.simulate(robot, ki0, lab.Impulse(3.0), t_final=3.0, x0=x0, criteria=mt.criteria())


@pytest.fixture(scope="module")
def fig13_14():
    return mt.paper_fig13_14()


@pytest.fixture(scope="module")
def fig15():
    return mt.paper_fig15()


def errors(tr):
    return np.stack([tr.info[f"e_{p}_m"] for p in POINTS], axis=1)


def operating_jacobian(robot, q):
    return np.vstack([robot.point(q, link=1, at=1.0)["J"], robot.point(q, link=2, at=1.0)["J"]])


# --- the generalized inverse ------------------------------------------------------------


def random_spd(n):
    A = RNG.normal(size=(n, n))
    return A @ A.T + n * np.eye(n)


def test_generalized_inverse_is_the_pseudo_inverse_limit_of_khatibs_formula():
    """Jbar = M^-1 J^T (J M^-1 J^T)^+ (an independent evaluation with numpy's SVD
    pseudo-inverse of the rank-3 4x4 matrix) equals the closed form used."""
    for _ in range(5):
        J, M = RNG.normal(size=(4, 3)), random_spd(3)
        Minv = np.linalg.inv(M)
        reference = Minv @ J.T @ np.linalg.pinv(J @ Minv @ J.T, rcond=1e-12)
        # 1e-9: both are well conditioned (cond(J) ~ 10); rounding stays ~1e-13
        np.testing.assert_allclose(generalized_inverse(J, M), reference, rtol=1e-9, atol=1e-12)


def test_J_Jbar_is_the_identity_on_the_range_of_J(robot, x0):
    q = x0[:3]
    J, M = operating_jacobian(robot, q), robot.mass_matrix(q)
    Jbar = generalized_inverse(J, M)
    np.testing.assert_allclose(J @ Jbar @ J, J, atol=1e-12)  # rounding only
    np.testing.assert_allclose(Jbar @ J, np.eye(3), atol=1e-12)
    # the one direction it cannot reach is the torso's length (robot and model share it)
    d = robot.joints(q)[:, 3] - robot.joints(q)[:, 2]
    n = np.concatenate([-d, d]) / np.linalg.norm(np.concatenate([-d, d]))
    np.testing.assert_allclose(J.T @ n, 0.0, atol=1e-12)
    np.testing.assert_allclose((np.eye(4) - J @ Jbar) @ n, n, atol=1e-12)
    # the CasADi path (the one the controller compiles) gives the same numbers
    sym = np.array(generalized_inverse(ca.DM(J), ca.DM(M)))
    np.testing.assert_allclose(sym, Jbar, rtol=1e-12, atol=1e-13)  # entries ~4: rounding


def test_damped_inverse_tends_to_the_exact_one(robot, x0):
    q = x0[:3]
    J, M = operating_jacobian(robot, q), robot.mass_matrix(q)
    exact = generalized_inverse(J, M)
    gap = [np.abs(generalized_inverse(J, M, lam) - exact).max() for lam in (1e-2, 1e-4, 1e-6)]
    # first order in the damping: each factor 100 less damping, ~100 x closer (50..200)
    assert 50 < gap[0] / gap[1] < 200 and 50 < gap[1] / gap[2] < 200
    assert gap[2] < 1e-3 * np.abs(exact).max()


# --- the fit ---------------------------------------------------------------------------


def test_fitted_model_follows_section_V(robot):
    (tib, m_t, L_t, _), (fem, m_f, L_f, _), (tor, m_o, L_o, I_o) = TABLE_III
    for reading in ("fitted", "torso", "rod"):
        p = fitted_model_params(robot.params, model_inertia=reading)
        legs, torso = p.links
        assert legs.length_m == pytest.approx(0.95 * (L_t + L_f), rel=1e-15)
        assert torso.length_m == L_o
        assert legs.mass_kg == pytest.approx(m_t + m_f, rel=1e-15)
        assert torso.mass_kg == m_o
        expected = m_o * L_o**2 / 12 if reading == "rod" else I_o  # Table III's torso
        assert torso.inertia == pytest.approx(expected, rel=1e-15)


def test_bent_knee_posture_puts_the_hip_at_the_models_leg_length(robot, x0):
    P = robot.joints(x0[:3])
    L1m = 0.95 * (robot.params.links[0].length_m + robot.params.links[1].length_m)
    assert np.linalg.norm(P[:, 2]) == pytest.approx(L1m, rel=1e-12)
    assert P[0, 2] == pytest.approx(0.0, abs=1e-12)  # hip over the ankle
    assert x0[:3].sum() == pytest.approx(0.0, abs=1e-12)  # torso vertical
    assert P[0, 1] > 0.05 and x0[1] < -0.5  # the knee bends forward, clearly


def test_fit_puts_the_operating_points_together(robot, ki0, x0):
    """theta_m = X_m^-1(X_r(theta_r)) exactly; dtheta_m = Jbar_m J_r dtheta_r, the
    least-squares match of the four point velocities (np.linalg.lstsq, independent)."""
    for _ in range(3):
        v = RNG.normal(0, 0.5, 3)
        x = np.concatenate([x0[:3], v])
        qm, vm = ki0.fit(x)
        Pm, _, Jm, _ = (np.array(a) for a in ki0.model_points(qm, np.zeros(2)))
        Pr, _, Jr, _ = (np.array(a) for a in ki0.robot_points(x0[:3], v))
        np.testing.assert_allclose(Pm, Pr, atol=1e-12)  # rounding only
        lstsq = np.linalg.lstsq(Jm, Jr @ v, rcond=None)[0]
        np.testing.assert_allclose(vm, lstsq, rtol=1e-10, atol=1e-12)


def test_recorded_error_is_zero_at_the_start_without_a_push(robot, ki0, x0):
    tr = lab.simulate(robot, ki0, None, t_final=0.5, x0=x0, criteria=mt.criteria())
    assert np.abs(errors(tr)).max() < 1e-12  # at rest and Ki = 0 nothing moves
    # the robot stands still, held by gravity compensation: its CoP is its CM
    assert tr.cop[0] == pytest.approx(robot.com(x0[:3])[0], rel=1e-9)


# --- Eq. (12) ------------------------------------------------------------------------------


def test_tracking_error_obeys_eq12(robot, x0, small_push):
    """A push on the robot alone: e(0) = 0, e'(0) = -J_r dv, then e'' + Kd e' + Kp e =
    0 with Kp = Kd = 10, i.e. e(t) = e'(0) (exp(s1 t) - exp(s2 t)) / (s1 - s2)."""
    q = x0[:3]
    J_push = robot.point(q, link=2, at=0.5)["J"]
    dv = np.linalg.solve(robot.mass_matrix(q), J_push[0] * 3.0)
    de0 = -operating_jacobian(robot, q) @ dv
    recorded = np.array([small_push.info[f"de_{p}_mps"][0] for p in POINTS])
    np.testing.assert_allclose(recorded, de0, rtol=1e-9, atol=1e-12)
    s1, s2 = -5 + math.sqrt(15), -5 - math.sqrt(15)  # roots of s^2 + 10 s + 10
    t = small_push.t
    predicted = np.outer((np.exp(s1 * t) - np.exp(s2 * t)) / (s1 - s2), de0)
    e = errors(small_push)
    peak = np.abs(e).max(axis=0)
    # The error obeys Eq. (12) in range(J_r); the one direction outside (the torso's
    # length) enters at second order, ~ |e| / L3 = 1 % of |e| (0.04 % is seen).
    assert (np.abs(e - predicted).max(axis=0) <= 0.01 * peak).all()
    assert peak[0] > 0.004  # the test is not vacuous: a 5 mm error, decaying
    assert np.abs(e[-1]).max() < 0.06 * peak.max()  # the closed form leaves 5.3 % at 3 s


def test_model_regulator_takes_its_desired_cm_as_an_expression(ki0):
    """Eq. (14) feeds an expression into copr's desired CM; the law must act exactly
    like a regulator built with that number."""
    ref = CoPRegulator(ki0.tracked, x_CM_des_m=0.03)
    x = ca.DM([0.05, 0.2, -0.3, 0.4])
    z = ca.DM([-20.0, 15.0])
    a = np.array(ki0.copr.law(x, z, x_CM_des=ca.DM(0.03)).zdot)
    b = np.array(ref.law(x, z).zdot)
    np.testing.assert_allclose(a, b, rtol=1e-12)
    assert ki0.copr.x_CM_des_m == 0.0  # the original is untouched


def test_impulse_reaching_the_model_changes_its_momentum_by_p_times_height(robot, x0):
    """Folded into the model's initial velocity: the angular momentum about the ankle
    ((M v)[0], since q[0] turns the whole chain about it) jumps by p z_push."""
    ctrl = controllers.make("tracking", robot, model_disturbance=lab.Impulse(17.0))
    plain = controllers.make("tracking", robot)
    z, z_plain = ctrl.initial_state(x0), plain.initial_state(x0)
    qm = z[:2]
    dH = (ctrl.tracked.mass_matrix(qm) @ (z[2:4] - z_plain[2:4]))[0]
    height = ctrl.tracked.point(qm, link=-1, at=0.5)["p"][1]
    assert dH == pytest.approx(17.0 * height, rel=1e-12)


@pytest.mark.parametrize(
    "bad, match",
    [
        (lab.Impulse(5.0, link=0), "top link"),
        (lab.Impulse(5.0, t=0.5), "t = 0"),
        ({"kind": "kick", "impulse_Ns": 3.0}, "kind"),
        ({"kind": "push", "force_N": 3.0}, "duration_s"),
        ({"kind": "impulse", "impulse_Ns": 3.0, "speed": 1}, "unknown key"),
        ("17 Ns", "not allowed"),
    ],
)
def test_bad_model_disturbance_is_refused(robot, bad, match):
    with pytest.raises(ValueError, match=match):
        controllers.make("tracking", robot, model_disturbance=bad)


def test_model_disturbance_from_a_study_mapping(robot):
    ctrl = controllers.make(
        "tracking", robot, model_disturbance={"kind": "push", "force_N": 100.0, "duration_s": 0.1}
    )
    assert ctrl.model_disturbances == (lab.Push(100.0, 0.1),)


# --- the studies ----------------------------------------------------------------------


@pytest.mark.parametrize("name", ["fig13_14", "fig15"])
def test_robot_recovers_with_its_cm_over_the_ankle(name, request):
    """Eq. (14): 'regulates the center of mass to end up over the ankles'."""
    s = request.getfixturevalue(name)["summary"]
    assert s["recovered"], s
    assert abs(s["com_final_m"]) < 1e-3  # CM_TOL_M; the bent-knee start had it 22.6 mm ahead
    assert abs(s["com_initial_m"]) > 0.02  # ... so the integrator had work to do
    assert s["knee_max_rad"] < -0.5  # the knee stays bent (the 0.95 factor's purpose)
    # 'able to closely follow the model': within 1 cm (Fig. 13's resolution)
    assert s["e_max_m"] < 0.01


@pytest.mark.parametrize("name", ["fig13_14", "fig15"])
def test_robot_cop_leaves_the_foot_by_the_bent_legs_cm_offset(name, request):
    """The robot's CoP deviates from the model's by the bent legs' static CM offset
    (robot CM minus model CM at the fit, from the two models' CM functions): at the
    end exactly that, and at the toe, where the model's CoP is clamped at 0.1 m, the
    robot's is 0.1 m plus that offset plus a small dynamic part."""
    s = request.getfixturevalue(name)["summary"]
    off = s["cm_offset_m"]
    assert 0.02 < off < 0.025  # 22.6 mm for Table III's legs at the bent-knee start
    # static: the steady-state CoPs differ by the CM offset; 0.1 mm covers the
    # integrator's last residue after 5 s (the CM is within 2e-6 m of the ankle)
    assert s["cop_dev_final_m"] == pytest.approx(off, abs=1e-4)
    assert s["cop_model_max_m"] == pytest.approx(0.1, abs=1e-3)  # the regulator's clamp
    # transient: beyond the toe by the offset, give or take 3 mm of dynamics (2 mm seen)
    assert s["cop_out_max_m"] == pytest.approx(off, abs=3e-3)
    assert 0.0 < s["cop_out_s"] < 0.5


def test_push_reaching_the_model_is_not_applied_twice(fig15):
    """With the push on both, Eq. (13)'s feed-forward must exclude the model's push:
    then only the robot-model mismatch of its effect drives the error.  Feeding it
    forward too doubles the push on the robot and gives the same error as not
    telling the model at all (20 mm)."""
    alone, _, _ = mt.trial(mt.STUDIES["paper-fig15"]["disturbance"], reaches_model=False)
    e_alone = np.abs(errors(alone)).max()
    assert fig15["summary"]["e_max_m"] < 0.2 * e_alone  # 2.0 mm against 20 mm


def test_default_trial_starts_bent_and_survives_a_small_push(robot):
    """What the registry-wide test would need for this controller (see default_trial)."""
    ctrl = controllers.make("tracking", robot, model_disturbance=lab.Impulse(5.0))
    tr = lab.simulate(robot, ctrl, lab.Impulse(5.0), **ctrl.default_trial())
    assert tr.recovered, tr.failure_detail
    assert abs(tr.com[-1, 0]) < 1e-3  # CM_TOL_M: over the ankle


def test_upright_rest_is_refused_naming_default_trial(robot):
    """Straight knees: the z rows of J_r vanish (an analytic fact: hip and head sit
    at their highest, dz/dq = 0), so cond(J_r) is infinite and Eq. (15) has no torque.
    The trial must stop with a ValueError that says where to start, not report a CoP
    of rounding noise as a "cop" failure."""
    ctrl = controllers.make("tracking", robot)
    J = operating_jacobian(robot, np.zeros(3))
    np.testing.assert_allclose(J[[1, 3]], 0.0, atol=1e-12)  # z rows: rounding only
    with pytest.raises(ValueError, match=r"ctrl\.default_trial\(\)") as err:
        lab.simulate(robot, ctrl, lab.Impulse(5.0), t_final=0.1)
    assert "x0 = [0.0, 0.0, 0.0]" in str(err.value)
    # a bent knee of 0.3 rad is far from singular: it starts (and here survives 0.5 s)
    x0 = np.array([0.15, -0.3, 0.15, 0.0, 0.0, 0.0])
    ctrl.check_start(x0)


def test_default_trial_is_declared_by_the_protocol(robot, x0):
    """The controller protocol's default_trial is None (the lab's defaults suit a
    controller that does not say otherwise: lqr on the same robot); tracking's starts
    from the bent knee and watches the CoP past the real foot, with the rest check
    relaxed to the fall bound, as the study's own criteria do."""
    assert controllers.make("lqr", robot).default_trial() is None
    trial = controllers.make("tracking", robot).default_trial()
    np.testing.assert_array_equal(trial["x0"], x0)
    assert trial["criteria"] == mt.criteria()
    base = lab.FailureCriteria()
    assert trial["criteria"].foot_m[1] > base.foot_m[1]  # wider than the foot
    assert trial["criteria"].rest_angle_rad == base.max_joint_rad


def test_paper_fig15_through_the_engine_is_the_direct_run_bit_for_bit(fig15, tmp_path):
    """lab.run_study("paper-fig15") runs the study in a worker, stores its summary
    and trajectory, and tabulates the stored result: the table is the direct call's
    summary, value for value (the store's JSON keeps floats exactly), in COLUMNS
    order; running again computes nothing."""
    out = tmp_path / "results"
    tables, stats = lab.run_studies(["paper-fig15"], out=out, jobs=1)
    table = tables["paper-fig15"]
    assert stats.computed == 1
    assert list(table.columns) == ["study", *mt.COLUMNS]
    assert list(fig15["summary"]) == list(mt.COLUMNS)  # COLUMNS is metrics' own order
    for k, v in fig15["summary"].items():
        got = table.iloc[0][k]
        assert got == v or (isinstance(v, float) and math.isnan(v) and math.isnan(got)), k
    folder = out / "paper-fig15"
    for f in ("table.csv", "table.md", "manifest.json", "paper-fig15.png"):
        assert (folder / f).exists(), f
    frame = pd.read_csv(folder / "trajectories" / "paper-fig15.csv")
    np.testing.assert_array_equal(frame["cop_m"], fig15["trajectory"].cop)  # every record
    again, stats = lab.run_studies(["paper-fig15"], out=out, jobs=1, write=False)
    assert (stats.computed, stats.from_store) == (0, 1)
    assert again["paper-fig15"].equals(table)


def test_a_python_study_that_fails_is_an_error_row_not_a_traceback(tmp_path):
    """A run() that raises (here: a variant keyword no one takes) is recorded
    by the worker; the table says so in its error column and the run goes on."""
    from dataclasses import replace

    from lab.engine import python_study as P

    st = replace(P.load("paper-fig15"), variant=(("no_such_keyword", 1),))
    tables, stats = lab.run_studies([st], out=tmp_path, jobs=1, write=False)
    row = tables["paper-fig15"].iloc[0]
    assert stats.errors == 1 and not row["recovered"]
    # trial() passes unknown keywords on to the controller, whose registry refuses them
    assert row["error"].startswith("ValueError") and "no_such_keyword" in row["error"]


def test_an_unknown_study_name_lists_the_python_studies_too():
    from lab.engine import python_study as P

    with pytest.raises(ValueError, match=r"Python studies: (.*, )?paper-fig13-14, paper-fig15"):
        P.load_any("paper-fig99")
