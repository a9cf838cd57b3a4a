"""Tests of the shrinking-horizon nonlinear recovery controller (controllers/nmpc.py).

Oracles: copr's own simulated failure (the controller must beat it), lqr_sat's law (at
rest nmpc is lqr_sat), the planner's boundary conditions, and the model's dynamics.
"""

from __future__ import annotations

import numpy as np
import pytest

import controllers
import lab
from lab.trajopt.planner import RecoveryPlanner, plan_torque


@pytest.fixture(scope="module")
def fig4():
    return lab.double_pendulum()


def test_registered_and_sampled(fig4):
    assert "nmpc" in controllers.available()
    ctrl = controllers.make("nmpc", fig4)
    assert ctrl.kind == "sampled" and ctrl.period_s == pytest.approx(2e-4)


def test_at_rest_it_is_lqr_sat(fig4):
    """Below the trigger no plan is made and the torque is lqr_sat's (Eq. 2, ankle
    clamped by Eq. 5; here the clamp is inactive)."""
    ctrl = controllers.make("nmpc", fig4)
    ref = controllers.make("lqr_sat", fig4)
    x = np.array([2e-4, -3e-4, 1e-4, 5e-4])  # every entry below the 1e-3 trigger
    ctrl.reset(np.zeros(4))
    u = ctrl.control(0.0, x).u
    K = ref.inner.K
    # 1e-9 N m: the same arithmetic in two compiled Functions
    np.testing.assert_allclose(u, -K @ x, atol=1e-9)
    assert ctrl._plan is None


def test_plan_starts_at_the_state_and_ends_at_rest_with_its_margins(fig4):
    """The planner's NLP: boundary conditions, and its margins (foot shrunk by 1 cm,
    F_normal >= 15 % of m g) at the constraint points; between them (evaluated here
    with the model's own forward-dynamics grf) the excursions stay inside the real
    foot, which is what the margins are for."""
    planner = RecoveryPlanner(fig4)  # 60 intervals of 50 ms, 7 points each
    x0 = np.concatenate([[0.0, 0.0], 20.0 * lab.trajopt.transcription.impulse_velocity(fig4)])
    plan = planner.plan(0.0, x0)
    assert plan.success, plan.status
    nodes = 0.5 * (1.0 - np.cos(np.pi * np.arange(7) / 6))
    t_nodes = (np.arange(60)[:, None] + nodes[None, :] * (1 - 1e-9)).ravel() * 0.05
    t_dense = np.linspace(0.0, 3.0, 3001)
    out = {}
    for name, t in (("nodes", t_nodes), ("dense", t_dense)):
        q, v, _ = plan.state_at(t)
        tau = plan_torque(fig4, plan, t)
        fz = np.array([fig4.grf(qq, vv, tt)[1] for qq, vv, tt in zip(q, v, tau)])
        out[name] = (q, v, -tau[:, 0] / fz, fz)
    q, v, cop, fz = out["dense"]
    np.testing.assert_allclose(np.r_[q[0], v[0]], x0, atol=1e-8)  # equality tolerance
    np.testing.assert_allclose(np.r_[q[-1], v[-1]], 0.0, atol=1e-8)
    mg = 70 * 9.81
    # at the constraint points: the margins, to IPOPT's tolerance (1e-6 of m g)
    assert np.abs(out["nodes"][2]).max() <= 0.09 + 1e-5
    assert out["nodes"][3].min() >= 0.15 * mg - 1e-3
    # between them: inside the real foot, and the foot well loaded
    assert np.abs(cop).max() <= 0.1
    assert fz.min() >= 0.1 * mg


def test_beats_copr_on_the_fig4_model(fig4):
    """24 N s at the torso middle: copr (the paper's controller, ~23.6 N s here) falls,
    nmpc recovers to upright rest under the simulator's own failure criteria."""
    push = lab.Impulse(24.0)
    copr = lab.simulate(fig4, controllers.make("copr", fig4), push)
    assert not copr.recovered
    tr = lab.simulate(fig4, controllers.make("nmpc", fig4), push)
    assert tr.recovered, (tr.failure, tr.failure_time, tr.failure_detail)
    assert np.nanmax(tr.info["solve_s"]) > 0  # it did plan
