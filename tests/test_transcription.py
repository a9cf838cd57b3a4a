"""Tests of ``lab.trajopt.transcription``: the C1 piecewise polynomials and the pointwise
physics of the recovery program.

Oracles: a cubic written by hand (which cubic Hermite interpolation reproduces
exactly), numpy's own polynomial arithmetic, the model's forward dynamics and ground
reaction (``grf``, ``cop``: the inverse dynamics must invert them), and the impulse's
definition ``M v+ = J_p^T (1, 0)``.
"""

from __future__ import annotations

import numpy as np
import pytest

import lab
from lab.trajopt import transcription as T


@pytest.fixture(scope="module")
def fig4():
    return lab.double_pendulum()


def test_discretization_refuses_bad_grids_naming_the_parameter():
    for kw, name in (
        ({"horizon_s": -1.0}, "horizon_s"),
        ({"intervals": 1}, "intervals"),
        ({"degree": 2}, "degree"),
        ({"points_per_interval": 1}, "points_per_interval"),
    ):
        args = {"horizon_s": 1.0, "intervals": 4, "degree": 3, "points_per_interval": 7, **kw}
        with pytest.raises(ValueError, match=name):
            T.Discretization(**args)
    d = T.Discretization(2.0, 8, 3, 5)
    assert d.h_s == 0.25
    nodes = d.nodes  # Chebyshev-Gauss-Lobatto: both ends, symmetric
    assert nodes[0] == 0.0 and nodes[-1] == 1.0
    np.testing.assert_allclose(nodes + nodes[::-1], 1.0, rtol=0, atol=1e-15)


def _cubic(t):
    """q(t) = 0.3 - 0.2 t + 0.5 t^2 - 0.1 t^3 and its derivatives, per joint scaled."""
    q = 0.3 - 0.2 * t + 0.5 * t**2 - 0.1 * t**3
    v = -0.2 + 1.0 * t - 0.3 * t**2
    a = 1.0 - 0.6 * t
    return q, v, a


def test_hermite_knots_reproduce_a_cubic_exactly():
    """Cubic Hermite interpolation of a cubic's knot values and rates is the cubic:
    q, v and a equal it everywhere (evaluated by ``evaluate_polynomials``)."""
    d = T.Discretization(2.0, 5, 3, 7)
    tk = d.knots_s
    q, v, _ = _cubic(tk)
    Q, V = np.vstack([q, 2 * q]), np.vstack([v, 2 * v])  # two joints, the second scaled
    C = T.hermite(Q, V, d.h_s, d.degree)
    knots = {"Q": Q, "V": V, "C": C, "S": np.eye(2), "t": tk, "h": np.full(d.intervals, d.h_s)}
    t = np.linspace(0.0, 2.0, 57)
    qe, ve, ae = T.evaluate_polynomials(knots, d, t)
    q_ref, v_ref, a_ref = _cubic(t)
    np.testing.assert_allclose(qe[:, 0], q_ref, rtol=0, atol=1e-13)
    np.testing.assert_allclose(ve[:, 0], v_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ae[:, 0], a_ref, rtol=0, atol=1e-11)
    np.testing.assert_allclose(qe[:, 1], 2 * q_ref, rtol=0, atol=1e-13)


def test_poly_is_numpys_polynomial_in_local_time():
    rng = np.random.default_rng(3)
    Q0, V0, h = rng.normal(), rng.normal(), 0.03
    C = list(rng.normal(size=3))  # C_2 .. C_4: degree 4
    s = np.linspace(0.0, 1.0, 11)
    q, v, a = T.poly(Q0, V0, C, h, s)
    p = np.polynomial.Polynomial([Q0, h * V0, *C])  # in s
    np.testing.assert_allclose(q, p(s), rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(v, p.deriv()(s) / h, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a, p.deriv(2)(s) / h**2, rtol=1e-12, atol=1e-9)


def test_pack_and_unpack_are_inverse():
    rng = np.random.default_rng(1)
    nf, N, p = 2, 6, 4
    Q, V = rng.normal(size=(nf, N + 1)), rng.normal(size=(nf, N + 1))
    C = rng.normal(size=(N, p - 1, nf))
    w = T.pack(1.7, Q, V, C)
    assert w[0] == 1.7 and w.size == 1 + 2 * nf * (N + 1) + (p - 1) * nf * N
    back = T.unpack(w, nf, N, p)
    for key, ref in (("Q", Q), ("V", V), ("C", C)):
        np.testing.assert_array_equal(back[key], ref)
    np.testing.assert_array_equal(T.unpack(T.pack(None, Q, V, C), nf, N, p, start=0)["C"], C)


def test_inverse_dynamics_inverts_the_models_forward_dynamics(fig4):
    """tau from (q, v, a), fed to the model's forward dynamics, gives a back; the ground
    reaction and the CoP are the model's own ``grf`` and Eq. (5) ``cop``."""
    rng = np.random.default_rng(8)
    q = rng.normal(0.0, 0.3, size=(6, 2))
    v = rng.normal(0.0, 1.0, size=(6, 2))
    a = rng.normal(0.0, 2.0, size=(6, 2))
    out = T.inverse_dynamics_numeric(fig4, q, v, a)
    for i in range(len(q)):
        tau = out["tau"][i]
        np.testing.assert_allclose(fig4.forward_dynamics(q[i], v[i], tau), a[i], atol=1e-10)
        fx, fz = fig4.grf(q[i], v[i], tau)
        np.testing.assert_allclose([out["f_tangent"][i], out["f_normal"][i]], [fx, fz], rtol=1e-10)
        assert out["cop"][i] == pytest.approx(fig4.cop(q[i], v[i], tau), rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("free", [None, [0]])
def test_impulse_velocity_is_the_impulse_map(fig4, free):
    """``M v+ = J_p^T (1, 0)`` on the free joints (all, or the ankle with the hip
    welded: the locked rate zero)."""
    point = (-1, 0.5)
    v = T.impulse_velocity(fig4, point, free)
    M = fig4.mass_matrix(np.zeros(2))
    J = fig4.point(np.zeros(2), link=point[0], at=point[1])["J"]
    idx = [0, 1] if free is None else free
    np.testing.assert_allclose((M @ v)[idx], J[0, idx], rtol=1e-12, atol=1e-12)
    if free is not None:
        assert v[1] == 0.0
