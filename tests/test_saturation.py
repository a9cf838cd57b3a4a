"""Tests of the ankle saturation wrapper (controllers.saturation) and ``lqr_sat``.

Oracles: at upright rest the normal force is m g whatever the torques (the centre of
mass has no vertical acceleration there), so the foot maps by hand to the ankle
torques [-hi m g, -lo m g]; elsewhere the model's Eq. (5) CoP (``model.cop``) on
the clamped torque, and a root search of it along the ankle torque.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq

import controllers
import lab
from controllers.lqr import lqr_gain
from controllers.saturation import AnkleSaturation

FOOT = (-0.07, 0.12)  # [m] asymmetric, so that a swapped edge shows


@pytest.fixture(scope="module")
def sat(dip):
    return AnkleSaturation(controllers.make("lqr", dip), foot_m=FOOT)


def _cop_past(tau0, model, q, v, tau1, edge):
    """[m] how far Eq. (5)'s CoP lies past ``edge`` with the ankle torque ``tau0``."""
    return model.cop(q, v, np.array([tau0, tau1])) - edge


def test_at_upright_rest_the_foot_is_a_static_torque_interval(dip, sat):
    mg = dip.total_mass_kg * dip.g
    lo, hi = -FOOT[1] * mg, -FOOT[0] * mg
    x = np.zeros(4)
    for tau0, tau1 in ((500.0, 40.0), (-300.0, -80.0), (20.0, 0.0), (-60.0, 300.0)):
        u = sat.clamp_numeric(x, np.array([tau0, tau1]))
        # 1e-9 N m: rounding of m g and of the model's Eq. (5) on torques of ~1e2
        assert u[0] == pytest.approx(min(max(tau0, lo), hi), abs=1e-9)
        assert u[1] == tau1  # the hip torque passes untouched


def test_clamped_torque_puts_the_cop_on_the_edge_it_crossed(dip, sat):
    """Away from rest: a torque whose CoP leaves the foot is clamped to the ankle torque
    whose CoP is on that edge (found here by a root search on ``model.cop``); one whose
    CoP is inside is returned as it is."""
    rng = np.random.default_rng(5)
    n_clamped = 0
    for _ in range(12):
        q, v = rng.uniform(-0.2, 0.2, 2), rng.uniform(-0.8, 0.8, 2)
        tau = np.array([rng.normal(0, 150), rng.normal(0, 60)])
        x = np.r_[q, v]
        u = sat.clamp_numeric(x, tau)
        cop = dip.cop(q, v, tau)
        if FOOT[0] <= cop <= FOOT[1]:
            np.testing.assert_array_equal(u, tau)
            continue
        n_clamped += 1
        edge = FOOT[1] if cop > FOOT[1] else FOOT[0]
        # bracket: tau0 = 0 puts the CoP on the ankle (inside); 500 N m towards the edge
        # puts it ~0.7 m out, and Eq. (5)'s pole -B'/C0 lies beyond 1e3 N m at these states
        far = -np.sign(edge) * 500.0
        root = brentq(_cop_past, 0.0, far, args=(dip, q, v, tau[1], edge), xtol=1e-12)
        # 1e-8 N m: the root search's tolerance and rounding of the closed form
        assert u[0] == pytest.approx(root, abs=1e-8)
        assert dip.cop(q, v, u) == pytest.approx(edge, abs=1e-10)  # [m]
    assert n_clamped >= 3  # the draw did test the clamp


def test_lqr_sat_keeps_the_cop_exactly_in_the_foot(dip):
    """A 12 N s push: lqr's CoP leaves the foot; lqr_sat's stays within rounding of it,
    and the torques it applied are the clamp of -K x of the recorded states."""
    sat = controllers.make("lqr_sat", dip)
    tr = lab.simulate(dip, sat, lab.Impulse(12.0), t_final=2.0)
    # the clamp uses the plant's own Eq. (5): only rounding separates it from the edge
    assert np.abs(tr.monitor["cop_min"]).max() <= 0.1 + 1e-9
    assert np.abs(tr.monitor["cop_max"]).max() <= 0.1 + 1e-9
    K = lqr_gain(dip)
    free_tau = -tr.x @ K.T
    # 1e-9 of the torque scale: compiled rollout against numpy
    np.testing.assert_allclose(tr.info["tau0_unclamped"], free_tau[:, 0], atol=1e-9 * 1e3)
    assert np.abs(free_tau[:, 0]).max() > np.abs(tr.tau[:, 0]).max() + 1.0  # it clamped [N m]
    np.testing.assert_allclose(tr.tau[:, 1], free_tau[:, 1], atol=1e-9 * 1e3)
    free = lab.simulate(dip, controllers.make("lqr", dip), lab.Impulse(12.0), t_final=2.0)
    assert free.failure == "cop"


def test_lqr_sat_wraps_any_controller(dip):
    """A wrapper, not a subclass: around copr it changes nothing while copr keeps its
    own CoP inside the foot."""
    inner = controllers.make("copr", dip)
    wrapped = AnkleSaturation(inner)
    assert wrapped.kind == "continuous" and wrapped.nz == inner.nz
    a = lab.simulate(dip, inner, lab.Impulse(8.0), t_final=1.0)
    b = lab.simulate(dip, wrapped, lab.Impulse(8.0), t_final=1.0)
    # copr's CoP stays within 1 mm of the foot; where it touches the edge the clamp may
    # shave rounding off the ankle torque, hence a tolerance far below any dynamics
    np.testing.assert_allclose(a.q, b.q, atol=1e-6)


def test_the_sampled_face_clamps_each_command(dip):
    """Around a sampled controller (clqr with its own clamp off and a foot wider than
    the wrapper's) the wrapper is sampled at the inner period, and each command is the
    clamp of the inner one."""
    wide = dict(cop_clamp="none", foot_m=(-0.2, 0.2))
    inner = controllers.make("clqr", dip, **wide)
    outer = controllers.make("clqr", dip, **wide)
    wrapped = AnkleSaturation(outer, foot_m=FOOT)
    assert (wrapped.kind, wrapped.period_s) == ("sampled", inner.period_s)
    J = dip.point(np.zeros(2), link=-1, at=0.5)["J"]
    x = np.r_[0.0, 0.0, np.linalg.solve(dip.mass_matrix(np.zeros(2)), J[0] * 17.0)]
    inner.reset(x)
    wrapped.reset(x)
    want = inner.control(0.0, x)
    got = wrapped.control(0.0, x)
    assert got.info["tau0_unclamped"] == want.u[0]
    np.testing.assert_array_equal(got.u, wrapped.clamp_numeric(x, want.u))
    assert dip.cop(x[:2], x[2:], want.u) > FOOT[1]  # the state does need the clamp
    assert dip.cop(x[:2], x[2:], got.u) == pytest.approx(FOOT[1], abs=1e-10)  # [m]


@pytest.mark.parametrize("foot", [(0.05, 0.1), (-0.1, -0.05), (0.1, -0.1), ("a", 0.1), (0.1,)])
def test_a_foot_without_the_ankle_inside_is_refused(dip, foot):
    with pytest.raises(ValueError, match=r"foot_m = .* is not allowed"):
        controllers.make("lqr_sat", dip, foot_m=foot)
