"""Tests of the recoverability bound (lab.analysis.bound).

Oracles: closed forms (LIP ``m w d``, the rigid pendulum's linearized and exact
bounds, checked here against a scipy shooting of the same ODE), the simulator (open-
loop replay of the optimal torques), the model's forward dynamics (between grid
points), feasible-set inclusions (monotonicity) and the controllers' own simulated
failures.  Only the fixture ``base`` uses the default grid (240 intervals); the other
solves use 120 or fewer so that the file runs in well under two minutes on a shared
two-core machine.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import controllers
import lab
from lab.analysis.bound import TorqueReplay, recoverability_bound
from lab.analysis.references import RigidPendulum, lip_capture_impulse
from lab.cli.bound import add_cli

G = 9.81  # [m/s^2], as lab.core.params
FOOT_D = 0.1  # [m] the paper's half foot


@pytest.fixture(scope="module")
def fig4():
    return lab.double_pendulum()


@pytest.fixture(scope="module")
def base(fig4):
    """The default bound of the Fig. 4 model (240 intervals, degree 3)."""
    return recoverability_bound(fig4)


@pytest.fixture(scope="module")
def coarse(fig4):
    """The default problem on 30 intervals, for the monotonicity chains."""
    return recoverability_bound(fig4, intervals=30, warm_start=None)


# --------------------------------------------------------------------------------------
# the result and the discretization
# --------------------------------------------------------------------------------------
def test_result_is_frozen_and_complete(base):
    assert base.success, base.status
    with pytest.raises(AttributeError):
        base.impulse_Ns = 0.0
    n = len(base.t)
    for name in ("q", "v", "tau"):
        assert getattr(base, name).shape == (n, 2)
    for name in ("cop", "f_normal", "f_tangent"):
        assert getattr(base, name).shape == (n,)
    assert base.t[0] == 0.0 and base.t[-1] == pytest.approx(3.0)
    assert base.discretization.intervals == 240 and base.wall_time_s > 0
    df = base.to_frame()
    assert {"t_s", "q1_rad", "tau1_Nm", "cop_m", "f_normal_N"} <= set(df.columns)


def test_starts_with_the_simulators_impulse_and_ends_at_rest(fig4, base):
    """The state just after the push is the simulator's jump v+ = M^-1 J^T p (lab.sim.rollout),
    computed here by lab.sim.rollout itself; the end is upright rest."""
    from lab.sim import rollout

    _, jump, _ = rollout.plant(fig4, 1e-4, 1)
    W = np.array([[0.0], [1.0]])  # one channel on the top link
    p = np.array([base.impulse_Ns])
    x_plus = np.array(jump(np.zeros(4), p, W, np.array([0.5]))).ravel()
    # 1e-9 rad/s: the NLP's equality tolerance (constr_viol_tol 1e-9 on rows scaled by h)
    np.testing.assert_allclose(base.v[0], x_plus[2:], atol=1e-6)
    np.testing.assert_allclose(base.q[0], 0.0, atol=1e-9)
    np.testing.assert_allclose(base.q[-1], 0.0, atol=1e-8)
    np.testing.assert_allclose(base.v[-1], 0.0, atol=1e-6)


def test_refining_the_grid_moves_the_bound_less_than_one_percent(fig4, base):
    """120 -> 240 (the default) intervals.  The full table (module docstring of
    lab.analysis.bound) converges from below, about h^0.7; this doubling moves it by ~0.3 %."""
    half = recoverability_bound(fig4, intervals=120, warm_start=base)
    assert half.success, half.status
    change = abs(base.impulse_Ns - half.impulse_Ns) / base.impulse_Ns
    assert change < 0.01  # the requirement itself
    assert base.impulse_Ns > half.impulse_Ns  # convergence from below


def test_torques_reproduce_the_motion_between_grid_points(fig4, base):
    """Independent of the NLP's inverse dynamics: the model's forward dynamics, fed the
    recorded torque, gives the polynomial's acceleration, and the model's own grf gives
    the recorded normal force, at the dense points between the constraint points."""
    st = base.state_at(np.linspace(0.0, 3.0, 997))  # not aligned with the 240 knots
    a_fd = np.array(
        [fig4.forward_dynamics(q, v, tau) for q, v, tau in zip(st["q"], st["v"], st["tau"])]
    )
    # 1e-8 relative: double-precision solves of a 2x2 system with cond(M) ~ 20
    np.testing.assert_allclose(a_fd, st["a"], atol=1e-8 * np.abs(st["a"]).max())
    fz = np.array([fig4.grf(q, v, tau)[1] for q, v, tau in zip(st["q"], st["v"], st["tau"])])
    np.testing.assert_allclose(fz, st["f_normal"], atol=1e-8 * 700)


def test_dense_check_finds_what_a_coarse_grid_hides(fig4):
    """On 20 intervals of degree 4 with 5 constraint points and no added points, the
    normal force goes negative between the points (-16 N: the known pitfall); the
    default added points bring every scaled row back within check_tol."""
    grid = dict(intervals=20, degree=4, points_per_interval=5)
    hidden = recoverability_bound(fig4, **grid, refine_rounds=0, warm_start=None)
    assert hidden.max_scaled_violation > hidden.options["check_tol"]
    assert hidden.min_normal_N < 0.0
    fixed = recoverability_bound(fig4, **grid, warm_start=hidden)
    assert fixed.options["added_points"] > 0
    assert fixed.max_scaled_violation <= fixed.options["check_tol"]
    # Adding constraints can only shrink the feasible set: the bound does not grow
    # (1e-6 N s: IPOPT's tolerance on a value of ~25).
    assert fixed.impulse_Ns <= hidden.impulse_Ns + 1e-6


# --------------------------------------------------------------------------------------
# analytic references
# --------------------------------------------------------------------------------------
def _shooting_bound(I, m, l, lever, d, g=G):
    """Independent of lab.analysis.references: integrate the rigid pendulum with the CoP on the
    front edge (Eq. 5 with F = m (g + z'')) and bisect on the initial rate for the
    largest one that stops before q* = asin(d / l)."""
    qs = math.asin(d / l)

    def rhs(t, y):
        q, w = y
        num = m * g * (l * math.sin(q) - d) + d * m * l * math.cos(q) * w * w
        return [w, num / (I - d * m * l * math.sin(q))]

    def stops(t, y):
        return y[1]

    def passes(t, y):
        return y[0] - qs

    stops.terminal, stops.direction = True, -1
    passes.terminal, passes.direction = True, 1
    lo, hi = 0.0, 2.0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        sol = solve_ivp(rhs, (0, 60), [0.0, mid], events=[stops, passes], rtol=1e-11, atol=1e-13)
        lo, hi = (mid, hi) if len(sol.t_events[0]) else (lo, mid)
    return I * lo / lever


def test_closed_forms_match_shooting_and_the_lip():
    """lab.analysis.references against an independent ODE shooting and the LIP formula."""
    # Fig. 4 with the hip locked, by hand: a uniform 2 m rod of 70 kg about its end.
    I, m, l, lever = 70.0 * 2.0**2 / 3.0, 70.0, 1.0, 1.5
    rp = RigidPendulum.from_model(lab.double_pendulum())
    assert (rp.inertia_kgm2, rp.com_m, rp.lever_m) == pytest.approx((I, l, lever))
    # 1e-9: bisection to 2^-50 and rtol 1e-11 in the shooting
    assert rp.nonlinear_impulse(FOOT_D) == pytest.approx(
        _shooting_bound(I, m, l, lever, FOOT_D), rel=1e-9
    )
    w = math.sqrt(m * G * l / I)
    assert rp.linear_impulse(FOOT_D) == pytest.approx(I * w * FOOT_D / (l * lever), rel=1e-12)
    assert rp.linear_impulse(FOOT_D) == pytest.approx(16.88, abs=0.005)  # the LIP's ~17 N s
    # A point mass on a massless 1 m leg: the LIP's m w d at first order.
    assert lip_capture_impulse(70.0, 1.0, FOOT_D) == pytest.approx(70 * math.sqrt(G) * 0.1)
    assert lip_capture_impulse(70.0, 1.0, FOOT_D) == pytest.approx(21.9, abs=0.05)


def _point_mass():
    link = lab.Link(70.0, 1.0, com_frac=1.0, inertia_kgm2=0.0, name="point mass")
    return lab.build_model(lab.ChainParams(links=(link,), name="point_mass"))


@pytest.mark.parametrize(
    "case",
    ["lip_point_mass", "fig4_hip_locked"],
)
def test_program_agrees_with_the_analytic_bound(case, fig4):
    """The NLP against the closed forms.  What the linearization explains: the exact
    nonlinear bound is below m w d (resp. I w d / (l h_p)) by -0.13 % (point mass) and
    -0.08 % (Fig. 4, hip locked): the normal force's centripetal part and sin q vs q,
    of relative order (d / l)^2 and k d / l.  What the horizon explains: T = 3 s keeps
    1 - 3 e^(-w T) of the linear bound, -0.025 % and -0.09 %.  The program must match
    the exact value with both corrections to 0.05 %, tighter than the 0.15-0.17 % of the
    corrections, so the test fails if the program matched the linear value instead."""
    if case == "lip_point_mass":
        model, point, kw = _point_mass(), (0, 1.0), {"warm_start": None}
        linear = 70.0 * math.sqrt(G / 1.0) * FOOT_D  # m w d, written out
    else:
        model, point, kw = fig4, (-1, 0.5), {"hip_locked": True}
        I = 70.0 * 2.0**2 / 3.0
        linear = I * math.sqrt(70.0 * G * 1.0 / I) * FOOT_D / (1.0 * 1.5)
    rp = RigidPendulum.from_model(model, point)
    exact = rp.nonlinear_impulse(FOOT_D)
    horizon = rp.linear_impulse(FOOT_D, 3.0) / rp.linear_impulse(FOOT_D)
    res = recoverability_bound(model, point, **kw)
    assert res.success, res.status
    assert res.impulse_Ns == pytest.approx(exact * horizon, rel=5e-4)
    # and the linearized value is off by what the two corrections say, no more
    assert 1e-3 < (linear - res.impulse_Ns) / linear < 2.5e-3


# --------------------------------------------------------------------------------------
# the replay in the simulator
# --------------------------------------------------------------------------------------
def test_open_loop_replay_follows_the_optimum_and_comes_back_to_rest(fig4):
    """The optimum's torques, replayed open loop (zero-order hold of each period's mean
    torque) in lab.simulate.  The NLP's motion solves Eq. (1) exactly with its torque,
    so the replay's only discretization error is the hold, O(period^2), which the
    instability (eigenvalues 2.7 and 7.2 /s) amplifies: halving the period divides the
    drift by ~4.  The CoP is judged over [0, 2.5 s], before the return swing: in the
    last 0.5 s the hip's fast mode multiplies the drift by e^(7.2 * 0.5) ~ 40 and at a
    period of 1e-4 s it moves the CoP ~2 mm beyond the NLP's own (halving the period
    cuts that to 0.5 mm: it is the hold's error, not the NLP's).  Everything else
    (normal force, joint and torso angles, back at rest at 3 s) is judged by the
    simulator over the whole horizon.

    The bound is solved with margins on the two state constraints the optimum rides on,
    F_normal >= 5 % of the weight and the hip 0.01 rad inside +-pi/2 (together they
    cost 0.2 % of the bound): on the default's free-fall arcs F_normal = 0 and the
    CoP is 0 / 0, so no replay can pass the simulator's "lift" test (F > 0), and a drift
    of 1e-6 rad past the hip's limit is a "fall"."""
    mg = 70.0 * G
    edge = math.pi / 2 - 0.01  # [rad]
    res = recoverability_bound(
        fig4, min_normal_N=0.05 * mg, joint_range_rad=[(-edge, edge)] * 2, intervals=120
    )
    assert res.success, res.status
    no_cop = lab.FailureCriteria(cop_tol_m=1.0)  # the CoP is judged below, in its window
    drift, runs = {}, {}
    for period in (2e-4, 1e-4):
        tr = lab.simulate(
            fig4,
            TorqueReplay(res, period_s=period),
            lab.Impulse(res.impulse_Ns),
            t_final=3.0,
            dt=1e-4,
            criteria=no_cop,
        )
        drift[period] = np.abs(tr.q - res.state_at(tr.t)["q"]).max(axis=1)
        runs[period] = tr
    tr = runs[1e-4]
    # lift, fall (joint and torso angles) over 3 s, and within the rest tolerance at 3 s
    assert tr.recovered, (tr.failure, tr.failure_time, tr.failure_detail)
    assert tr.monitor["f_normal_min"].min() > 0.9 * 0.05 * mg  # 10 %: the hold's error
    # The CoP within the collocation tolerance: the dense check's largest CoP excess
    # (between the NLP's constraint points) plus the simulator's own 1 mm slack.
    tol = res.max_cop_violation_m + 1e-3
    window = tr.t[:-1] < 2.5
    assert tr.monitor["cop_min"][window].min() >= -0.1 - tol
    assert tr.monitor["cop_max"][window].max() <= 0.1 + tol
    # second order in the period: 3..5 around 4, over the window, past the first 0.1 s
    # (there the drift is at round-off)
    sel = (tr.t > 0.1) & (tr.t < 2.5)
    assert 3.0 < np.median(drift[2e-4][sel] / drift[1e-4][sel]) < 5.0
    assert drift[1e-4][tr.t < 2.5].max() < 1e-3  # [rad], 2 % of the rest tolerance


# --------------------------------------------------------------------------------------
# monotonicity: bigger feasible sets, bigger bounds
# --------------------------------------------------------------------------------------
def test_bound_grows_with_the_foot(fig4, coarse):
    """At a fixed grid the feasible set grows with the foot, so the bound does; each
    solve starts from the smaller foot's optimum, which is feasible for the larger."""
    small = recoverability_bound(fig4, foot=(-0.05, 0.05), intervals=30, warm_start=coarse)
    large = recoverability_bound(fig4, foot=(-0.15, 0.15), intervals=30, warm_start=coarse)
    assert small.success and large.success
    # 1 %: well above the solver's tolerance, well below the changes (~10 %)
    assert small.impulse_Ns < 0.99 * coarse.impulse_Ns < 0.98 * large.impulse_Ns


def test_bound_grows_with_the_hip_range_and_falls_to_the_hip_locked_value(fig4, coarse):
    locked = recoverability_bound(fig4, hip_locked=True, intervals=30)
    prev = locked
    values = [locked.impulse_Ns]
    for r in (0.01, 0.5, 1.0):
        prev = recoverability_bound(
            fig4, joint_range_rad=[None, (-r, r)], intervals=30, warm_start=prev
        )
        assert prev.success, prev.status
        values.append(prev.impulse_Ns)
    values.append(coarse.impulse_Ns)  # +-pi/2, the failure criteria's range
    assert np.all(np.diff(values) > -1e-6), values  # 1e-6 N s: solver tolerance
    assert values[-1] > 1.3 * values[0]  # the hip strategy is worth >30 % here
    # +-0.01 rad of hip is within 2 % of the locked value: at 1000 N m the hip can do
    # little in 0.01 rad (a hip swing of 0.01 rad moves the centre of mass by ~2.5 mm)
    assert values[1] == pytest.approx(values[0], rel=0.02)


# --------------------------------------------------------------------------------------
# friction, and the controllers
# --------------------------------------------------------------------------------------
def test_friction_cone(fig4, base):
    """The frictionless optimum leans on friction (F_normal -> 0 on free-fall arcs with
    f_t != 0); with mu = 1 the bound is lower and the cone holds on the dense grid."""
    assert base.friction_needed > 2.0
    res = recoverability_bound(fig4, friction=1.0, intervals=120, warm_start=base)
    assert res.success, res.status
    assert res.impulse_Ns < base.impulse_Ns
    loaded = res.f_normal > 0.05 * 70 * G  # where the ratio is well defined
    # 1e-2: check_tol (1e-3 of m g) over F_normal >= 0.05 m g -> 2e-2 at worst; half that
    assert np.max(np.abs(res.f_tangent[loaded]) / res.f_normal[loaded]) < 1.0 + 2e-2


def test_the_failure_rules_friction_is_the_bounds_default(fig4, coarse):
    """One rule for the bound and the simulator: criteria with a Coulomb cone give the
    same program as the explicit ``friction`` (the same number, to IPOPT's tolerance),
    its optimum holds the cone where the frictionless one does not, and an explicit
    value still wins."""
    rule = lab.FailureCriteria(friction=0.8)
    kw = dict(intervals=30, warm_start=coarse)
    by_rule = recoverability_bound(fig4, criteria=rule, **kw)
    explicit = recoverability_bound(fig4, friction=0.8, **kw)
    assert by_rule.impulse_Ns == pytest.approx(explicit.impulse_Ns, rel=1e-6)
    assert by_rule.options["friction"] == 0.8
    assert coarse.friction_needed > 0.8  # the cone binds: unlimited friction is used ...
    loaded = by_rule.f_normal > 0.05 * 70 * G  # ... and held here (tolerance as above)
    ratio = np.abs(by_rule.f_tangent[loaded]) / by_rule.f_normal[loaded]
    assert ratio.max() < 0.8 + 2e-2
    wins = recoverability_bound(fig4, criteria=rule, friction=5.0, intervals=30, warm_start=None)
    assert wins.options["friction"] == 5.0


@pytest.mark.parametrize("name", ["lqr", "lqr_sat", "copr", "copr_hip"])
def test_no_controller_survives_more_than_the_bound(fig4, base, name):
    """Each controller fails at the bound + 2 % + 0.1 N s: 2 % covers the bound's
    discretization deficit (convergence from below; the extrapolation of the refinement
    table is ~0.5 % above the 240-interval value), and 0.1 N s the bisection resolution
    of a survivable impulse."""
    push = base.impulse_Ns * 1.02 + 0.1
    tr = lab.simulate(fig4, controllers.make(name, fig4), lab.Impulse(push))
    assert not tr.recovered


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------
def test_cli_prints_the_bound_last(fig4):
    parser = argparse.ArgumentParser(prog="balance-lab")
    add_cli(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["bound", "--model", "fig4", "--intervals", "20", "--hip-locked"])
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = args.func(args)
    assert code == 0
    last = out.getvalue().strip().splitlines()[-1]
    rp = RigidPendulum.from_model(fig4)
    # 1 %: the closed form against a 20-interval grid
    assert float(last) == pytest.approx(rp.nonlinear_impulse(FOOT_D), rel=0.01)


def test_bad_arguments_are_refused(fig4):
    with pytest.raises(ValueError, match="foot"):
        recoverability_bound(fig4, foot=(0.1, 0.2))
    with pytest.raises(ValueError, match="intervals"):
        recoverability_bound(fig4, intervals=1)
    with pytest.raises(ValueError, match="torque_limit_Nm"):
        recoverability_bound(fig4, torque_limit_Nm=(1.0,))
    with pytest.raises(ValueError, match="hip_locked"):
        recoverability_bound(_point_mass(), (0, 1.0), hip_locked=True)


def test_a_process_that_solved_the_bound_leaves_no_jit_folder(tmp_path):
    """The bound's compiled point functions (lab.trajopt.derivatives) are dropped at exit
    before the JIT folder is removed (lab.core.jit): nothing is left in the temp dir.
    The oracle is the file system after the process ends."""
    import os
    import subprocess
    import sys

    from lab.core.jit import jit_enabled

    if not jit_enabled():
        pytest.skip("no C compiler: nothing is compiled")
    code = (
        "import lab\n"
        "from lab.core import jit\n"
        "print(jit.JIT_DIR)\n"
        "lab.recoverability_bound(lab.double_pendulum(), intervals=6, warm_start=None)\n"
    )
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    folder = out.stdout.strip().splitlines()[0]
    assert folder.startswith(str(tmp_path)), folder  # the JIT folder was made in tmp_path
    assert not os.path.exists(folder), os.listdir(folder)
