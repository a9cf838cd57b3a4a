"""Tests of the full-state LQR of Eq. (2) (controllers.lqr).

Oracles: the paper's published K_LQR, python-control's ``lqr`` and ``dlqr``, the
closed-form scalar Riccati solutions, and the LQR's optimality: the cost of any other
stabilizing gain, from a Lyapunov equation, is larger.
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
import scipy.linalg

import controllers
import lab
from controllers.clqr import zoh
from controllers.lqr import Q_FIG4, R_FIG4, care_gain, dare_gain, lqr_gain, lqr_weights
from lab.core.paper import paper_data


@pytest.fixture(scope="module")
def fig4():
    return lab.double_pendulum()


def test_lqr_gain_equals_paper_K_LQR(fig4):
    """Section III: Fig. 4's model with Q = diag(1e4, 1e6, 1, 10), R = diag(100, 100)
    gives the published K_LQR; the paper prints four significant digits, so 0.1 %."""
    K_text = np.array([[1383.0, 347.6, 508.2, 151.0], [299.2, 366.6, 131.6, 77.62]])
    # the data the tables read carries the same transcription
    paper = paper_data()
    np.testing.assert_array_equal(np.array(paper["lqr"]["K_LQR"]), K_text)
    assert paper["lqr"]["Q_diag"] == [1e4, 1e6, 1.0, 10.0]
    assert (Q_FIG4, R_FIG4) == ((1e4, 1e6, 1.0, 10.0), (100.0, 100.0))
    A, B = fig4.linearize()
    K, _, _ = control.lqr(A, B, np.diag([1e4, 1e6, 1, 10]), np.diag([100, 100]))
    np.testing.assert_allclose(K, K_text, rtol=1e-3)
    # the lab's own gain (SciPy's Riccati solver, called as python-control calls it)
    # is python-control's bit for bit
    np.testing.assert_array_equal(lqr_gain(fig4), K)


def test_discrete_gain_equals_python_controls_dlqr(fig4):
    """clqr's ``(K, P)`` (:func:`controllers.lqr.dare_gain`) equal ``control.dlqr``'s
    bit for bit, and ``P`` solves the discrete Riccati equation."""
    Ad, Bd = zoh(*fig4.linearize(), 0.01)
    Q, R = np.diag([1e4, 1e6, 1, 10]), np.diag([100.0, 100.0])
    K, P = dare_gain(Ad, Bd, Q, R)
    K_ref, P_ref, _ = control.dlqr(Ad, Bd, Q, R)
    np.testing.assert_array_equal(K, K_ref)
    np.testing.assert_array_equal(P, P_ref)
    S = Bd.T @ P @ Bd + R
    residual = Ad.T @ P @ Ad - Ad.T @ P @ Bd @ np.linalg.solve(S, Bd.T @ P @ Ad) + Q - P
    # 1e-9 of P: the residual of a backward-stable solver at P's condition (~2e5)
    assert np.abs(residual).max() <= 1e-9 * np.abs(P).max()


@pytest.mark.parametrize("a, b, q, r", [(2.0, 1.0, 3.0, 0.5), (-1.0, 0.2, 10.0, 4.0),
                                        (0.0, 3.0, 1.0, 1.0)])  # fmt: skip
def test_scalar_gains_are_the_closed_form_riccati_roots(a, b, q, r):
    """Continuous: 2 a X - b^2 X^2 / r + q = 0, stabilizing root X = r (a + s) / b^2,
    s = sqrt(a^2 + b^2 q / r), so K = (a + s) / b.  Discrete: b^2 P^2 + (r (1 - a^2) -
    q b^2) P - q r = 0, the positive root, and K = a b P / (b^2 P + r)."""
    A, B, Q, R = (np.array([[v]]) for v in (a, b, q, r))
    s = math.sqrt(a * a + b * b * q / r)
    # 1e-12: one Riccati solve of a 1x1 problem, rounding only
    assert care_gain(A, B, Q, R)[0, 0] == pytest.approx((a + s) / b, rel=1e-12)
    ad, bd = 0.9 + 0.3 * a, 0.1 * b  # a discrete pair, stable or not
    c1 = r * (1 - ad * ad) - q * bd * bd
    P = (-c1 + math.sqrt(c1 * c1 + 4 * bd * bd * q * r)) / (2 * bd * bd)
    K, Pd = dare_gain(np.array([[ad]]), np.array([[bd]]), Q, R)
    assert Pd[0, 0] == pytest.approx(P, rel=1e-10)  # the root formula loses ~4 digits
    assert K[0, 0] == pytest.approx(ad * bd * P / (bd * bd * P + r), rel=1e-10)


def test_the_gain_equals_the_hamiltonians_stable_subspace(fig4):
    """A second implementation of the continuous Riccati solution, independent of
    SciPy's Schur method: X = U2 U1^-1 from the eigenvectors of the Hamiltonian
    [[A, -B R^-1 B'], [-Q, -A']] whose eigenvalues have negative real part."""
    A, B = fig4.linearize()
    Q, R = lqr_weights(fig4)
    n = A.shape[0]
    H = np.block([[A, -B @ np.linalg.solve(R, B.T)], [-Q, -A.T]])
    lam, V = np.linalg.eig(H)
    stable = V[:, lam.real < 0]
    assert stable.shape[1] == n  # a Hamiltonian's spectrum is symmetric about the axis
    X = np.real(stable[n:] @ np.linalg.inv(stable[:n]))
    K = np.linalg.solve(R, B.T @ X)
    # 1e-9: an inverse of eigenvectors of well separated eigenvalues (|lambda| 2.7 and
    # 8.1) loses a few digits, not more; a wrong gain (another root, B transposed) is O(1) off
    np.testing.assert_allclose(lqr_gain(fig4), K, rtol=1e-9)


def test_the_discrete_gain_is_the_limit_of_the_riccati_recursion(fig4):
    """A second implementation of dare_gain: value iteration P <- A'PA - A'PB (B'PB +
    R)^-1 B'PA + Q from P = Q, the finite-horizon cost-to-go, converges to the
    stabilizing solution; its gain is the same."""
    Ad, Bd = zoh(*fig4.linearize(), 0.01)
    Q, R = np.diag(Q_FIG4), np.diag(R_FIG4)
    P = Q.copy()
    for _ in range(20000):  # converges in several hundred steps at 10 ms
        S = Bd.T @ P @ Bd + R
        P_next = Ad.T @ P @ Ad - Ad.T @ P @ Bd @ np.linalg.solve(S, Bd.T @ P @ Ad) + Q
        if np.abs(P_next - P).max() <= 1e-13 * np.abs(P).max():
            break
        P = P_next
    K_it = np.linalg.solve(Bd.T @ P @ Bd + R, Bd.T @ P @ Ad)
    K, P_lab = dare_gain(Ad, Bd, Q, R)
    # 1e-8: the recursion stops at a step of 1e-13 of P, and its geometric tail and the
    # rounding at P's condition (~2e5) leave a few digits more; a wrong formula is O(1) off
    np.testing.assert_allclose(P_lab, P, rtol=1e-8)
    np.testing.assert_allclose(K, K_it, rtol=1e-8)
    assert np.abs(np.linalg.eigvals(Ad - Bd @ K)).max() < 1  # stabilizing


def _cost(A, B, K, Q, R, x0):
    """The infinite-horizon cost of u = -K x from x0: x0' S x0, S from the Lyapunov
    equation (A - B K)' S + S (A - B K) + Q + K' R K = 0."""
    Acl = A - B @ K
    S = scipy.linalg.solve_continuous_lyapunov(Acl.T, -(Q + K.T @ R @ K))
    return float(x0 @ S @ x0)


def test_the_gain_is_optimal_among_nearby_gains(fig4):
    """Eq. (2)'s K minimises the quadratic cost: any perturbed stabilizing gain costs
    more, from every start state tried, and K's own cost is x0' X x0."""
    A, B = fig4.linearize()
    Q, R = lqr_weights(fig4)
    K = lqr_gain(fig4)
    assert np.linalg.eigvals(A - B @ K).real.max() < 0
    rng = np.random.default_rng(3)
    X = scipy.linalg.solve_continuous_are(A, B, Q, R)
    n_compared = 0
    for _ in range(5):
        x0 = rng.normal(size=4)
        best = _cost(A, B, K, Q, R, x0)
        # 1e-8: two Riccati/Lyapunov solves of a problem with condition ~2e5
        assert best == pytest.approx(float(x0 @ X @ x0), rel=1e-8)
        for _ in range(4):
            dK = 0.02 * rng.normal(size=K.shape) * np.abs(K)
            if np.linalg.eigvals(A - B @ (K + dK)).real.max() < 0:
                assert _cost(A, B, K + dK, Q, R, x0) > best
                n_compared += 1
    assert n_compared >= 10  # the draws did test perturbed gains


def test_default_weights_follow_fig4s_pattern_on_any_chain():
    """Fig. 4's weights on the double pendulum; 1e4 on the ankle, 1e6 on the joints
    above, 1 and 10 on the rates, 100 on every torque for a longer chain."""
    Q, R = lqr_weights(lab.double_pendulum())
    np.testing.assert_array_equal(np.diag(Q), [1e4, 1e6, 1.0, 10.0])
    np.testing.assert_array_equal(R, np.diag([100.0, 100.0]))
    biped = lab.planar_biped()
    Q, R = lqr_weights(biped)
    n = biped.nq
    np.testing.assert_array_equal(np.diag(Q), [1e4] + [1e6] * (n - 1) + [1.0] + [10.0] * (n - 1))
    np.testing.assert_array_equal(R, 100.0 * np.eye(n))
    Qm, _ = lqr_weights(lab.double_pendulum(), Q=np.diag([1.0, 2.0, 3.0, 4.0]))
    np.testing.assert_array_equal(Qm, np.diag([1.0, 2.0, 3.0, 4.0]))  # a matrix as it is


def test_the_controller_applies_minus_K_x_in_a_trial(fig4):
    """Through the simulator: every recorded torque is -K x of the recorded state,
    with K python-control's, and the trial recovers from a 5 N s push."""
    ctrl = controllers.make("lqr", fig4)
    A, B = fig4.linearize()
    K, _, _ = control.lqr(A, B, np.diag(Q_FIG4), np.diag(R_FIG4))
    tr = lab.simulate(fig4, ctrl, lab.Impulse(5.0), t_final=2.0)
    assert tr.recovered
    # 1e-9 of the torque scale: the compiled rollout's arithmetic against numpy's
    scale = np.abs(tr.tau).max()
    np.testing.assert_allclose(tr.tau, -tr.x @ K.T, rtol=0, atol=1e-9 * scale)
    np.testing.assert_array_equal(ctrl.control_numeric(tr.x[10]), -K @ tr.x[10])


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(Q=(1.0, 2.0)), "Q"),  # wrong size
        (dict(Q=(1.0, 2.0, "x", 4.0)), "Q"),  # not numbers
        (dict(Q=(1.0, math.nan, 1.0, 1.0)), "Q"),  # not finite
        (dict(Q=(1.0, -1.0, 1.0, 1.0)), "Q"),  # not positive semidefinite
        (dict(Q=[[1, 2, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]), "Q"),  # asymmetric
        (dict(R=(-1.0, 1.0)), "R"),  # not positive definite
        (dict(R=(0.0, 1.0)), "R"),  # semidefinite is not enough for R
    ],
)
def test_bad_weights_name_themselves(fig4, kwargs, name):
    with pytest.raises(ValueError, match=rf"^{name} = .* is not allowed: it must be"):
        controllers.make("lqr", fig4, **kwargs)
