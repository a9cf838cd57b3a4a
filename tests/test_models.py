"""lab.core.models: the chain builder against a hand derivation and finite differences
(the paper's published LQR gain: tests/test_lqr.py)."""

import math

import numpy as np
import pytest

import lab
from lab.core.params import ChainParams, Link

G = 9.81
RNG = np.random.default_rng(7)
# A deliberately asymmetric pendulum: com off mid-link, inertias not a rod's, so a
# formula that silently assumes uniform rods fails here.
ASYM = dict(m1=25.0, m2=45.0, L1=0.9, L2=0.5, c1=0.4, c2=0.6, I1=1.1, I2=2.3)


def hand_derived(q, v, m1, m2, L1, L2, c1, c2, I1, I2):
    """M(q) and N(q, v) of the double pendulum, derived by hand (Lagrange with
    relative angles from vertical, com at c_i L_i): the textbook result."""
    a1, a2 = c1 * L1, c2 * L2
    cos2, sin2 = math.cos(q[1]), math.sin(q[1])
    M11 = I1 + I2 + m1 * a1**2 + m2 * (L1**2 + a2**2 + 2 * L1 * a2 * cos2)
    M12 = I2 + m2 * (a2**2 + L1 * a2 * cos2)
    M22 = I2 + m2 * a2**2
    h = m2 * L1 * a2 * sin2
    g1 = -(m1 * a1 + m2 * L1) * G * math.sin(q[0]) - m2 * a2 * G * math.sin(q[0] + q[1])
    g2 = -m2 * a2 * G * math.sin(q[0] + q[1])
    N = np.array([-h * (2 * v[0] * v[1] + v[1] ** 2) + g1, h * v[0] ** 2 + g2])
    return np.array([[M11, M12], [M12, M22]]), N


@pytest.fixture(scope="module")
def asym():
    return lab.double_pendulum(**ASYM)


@pytest.fixture(scope="module")
def fig4():
    return lab.double_pendulum()


@pytest.fixture(scope="module")
def biped():
    return lab.planar_biped()


def states(n, k=5):
    return [(RNG.uniform(-0.6, 0.6, n), RNG.uniform(-2, 2, n)) for _ in range(k)]


def test_mass_matrix_and_bias_equal_hand_derivation(asym):
    for q, v in states(2):
        M_ref, N_ref = hand_derived(q, v, **ASYM)
        # 1e-10 relative: both are closed forms in double precision; any modelling
        # difference (a wrong inertia term, a sign) is of order 1e-2 or more.
        np.testing.assert_allclose(asym.mass_matrix(q), M_ref, rtol=1e-10)
        np.testing.assert_allclose(asym.bias(q, v), N_ref, rtol=1e-10, atol=1e-9)


@pytest.mark.parametrize("name", ["fig4", "biped"])
def test_mass_matrix_symmetric_positive_definite(name, request):
    model = request.getfixturevalue(name)
    for q, _ in states(model.nq):
        M = model.mass_matrix(q)
        np.testing.assert_array_equal(M, M.T)
        assert np.linalg.eigvalsh(M).min() > 0


def test_forward_dynamics_solves_eq1(biped):
    for q, v in states(3):
        tau = RNG.normal(0, 50, 3)
        a = biped.forward_dynamics(q, v, tau)
        # Eq. (1): M a = tau - N.  1e-9: a 3x3 solve in double precision.
        np.testing.assert_allclose(
            biped.mass_matrix(q) @ a, tau - biped.bias(q, v), rtol=1e-9, atol=1e-9
        )


def fd_jacobian(f, q, h=1e-6):
    cols = []
    for i in range(len(q)):
        e = np.zeros(len(q))
        e[i] = h
        cols.append((f(q + e) - f(q - e)) / (2 * h))
    return np.column_stack(cols)


@pytest.mark.parametrize("name", ["asym", "biped"])
def test_point_and_com_jacobians_match_finite_differences(name, request):
    model = request.getfixturevalue(name)
    for q, v in states(model.nq, 3):
        for link in range(model.nq):
            at = RNG.uniform(0, 1)
            J = model.point(q, link, at)["J"]
            J_fd = fd_jacobian(lambda qq, lk=link, a=at: model.point(qq, lk, a)["p"], q)
            # central differences with h = 1e-6: truncation ~h^2 = 1e-12, rounding
            # ~eps/h = 1e-10; 1e-7 leaves a wide margin and still catches any error.
            np.testing.assert_allclose(J, J_fd, atol=1e-7)
            # dJ/dt v along the motion, by a finite difference in time
            h = 1e-6
            dJv = (
                model.point(q + h * v, link, at)["J"] - model.point(q - h * v, link, at)["J"]
            ) @ v
            np.testing.assert_allclose(
                model.point(q, link, at, v=v)["dJ_v"], dJv / (2 * h), atol=1e-6
            )
        jac = model.com_jacobians(q, v)
        J_fd = fd_jacobian(model.com, q)
        np.testing.assert_allclose(jac["Jx"], J_fd[0], atol=1e-7)
        np.testing.assert_allclose(jac["Jz"], J_fd[1], atol=1e-7)


def test_com_is_mass_weighted_mean_of_link_centres(asym):
    q = np.array([0.3, -0.5])
    p = ASYM
    c1 = p["c1"] * p["L1"] * np.array([math.sin(q[0]), math.cos(q[0])])
    c2 = p["L1"] * np.array([math.sin(q[0]), math.cos(q[0])]) + p["c2"] * p["L2"] * np.array(
        [math.sin(q.sum()), math.cos(q.sum())]
    )
    ref = (p["m1"] * c1 + p["m2"] * c2) / (p["m1"] + p["m2"])
    np.testing.assert_allclose(asym.com(q), ref, rtol=1e-12)


def test_linearize_matches_finite_differences(asym):
    A, B = asym.linearize()

    def f(x, tau):
        return np.concatenate([x[2:], asym.forward_dynamics(x[:2], x[2:], tau)])

    h = 1e-6
    A_fd = np.column_stack(
        [(f(h * e, np.zeros(2)) - f(-h * e, np.zeros(2))) / (2 * h) for e in np.eye(4)]
    )
    B_fd = np.column_stack(
        [(f(np.zeros(4), h * e) - f(np.zeros(4), -h * e)) / (2 * h) for e in np.eye(2)]
    )
    # 1e-6: central differences of a smooth function at h = 1e-6 (see above)
    np.testing.assert_allclose(A, A_fd, atol=1e-6)
    np.testing.assert_allclose(B, B_fd, atol=1e-6)


@pytest.mark.parametrize("name", ["asym", "biped"])
def test_static_lean_cop_lies_under_com(name, request):
    model = request.getfixturevalue(name)
    for q, _ in states(model.nq):
        tau = model.bias(q, np.zeros(model.nq))  # the torque that holds q at rest
        # exact statics: the foot carries the weight under the centre of mass
        assert model.cop(q, np.zeros(model.nq), tau) == pytest.approx(model.com(q)[0], abs=1e-12)


def test_cop_and_normal_force_from_com_acceleration(asym):
    """Eq. (5): x_cop = A tau / (B + C tau) with F = m (z_cm'' + g); F checked
    against z_cm'' from a finite difference along the motion."""
    m = asym.total_mass_kg
    for q, v in states(2):
        tau = RNG.normal(0, 80, 2)
        a = asym.forward_dynamics(q, v, tau)
        h = 1e-6
        dz = lambda qq, vv: asym.com_jacobians(qq, vv)["Jz"] @ vv  # noqa: E731
        zdd = (dz(q + h * v, v + h * a) - dz(q - h * v, v - h * a)) / (2 * h)
        fx, fz = asym.grf(q, v, tau)
        assert fz == pytest.approx(m * (zdd + G), rel=1e-6)  # FD accuracy, see above
        assert asym.cop(q, v, tau) == pytest.approx(-tau[0] / fz, rel=1e-9)
        xdd_dz = lambda qq, vv: asym.com_jacobians(qq, vv)["Jx"] @ vv  # noqa: E731
        xdd = (xdd_dz(q + h * v, v + h * a) - xdd_dz(q - h * v, v - h * a)) / (2 * h)
        assert fx == pytest.approx(m * xdd, rel=1e-6, abs=1e-6)


def test_cop_rate_terms_eq8_match_finite_difference(asym):
    """Eq. (8): dx_cop/dt = D + E u along the motion with u = dtau/dt."""
    for q, v in states(2):
        tau = np.array([RNG.normal(0, 40), RNG.normal(0, 40)])
        u = RNG.normal(0, 500, 2)
        a = asym.forward_dynamics(q, v, tau)
        D, E, _ = (np.array(t).ravel() for t in asym.fn.cop_rate_terms(q, v, tau))
        h = 1e-6
        rate = (
            asym.cop(q + h * v, v + h * a, tau + h * u)
            - asym.cop(q - h * v, v - h * a, tau - h * u)
        ) / (2 * h)
        assert D[0] + E @ u == pytest.approx(rate, rel=1e-6, abs=1e-9)


def test_ankle_range_puts_cop_on_the_foot_edges(asym):
    foot = (-0.07, 0.12)
    for q, v in states(2):
        tau = np.array([0.0, RNG.normal(0, 60)])
        lo, hi = (float(x) for x in asym.fn.ankle_range(q, v, tau, *foot))
        cops = sorted(asym.cop(q, v, np.array([t, tau[1]])) for t in (lo, hi))
        np.testing.assert_allclose(cops, foot, atol=1e-12)


def test_energy_is_kinetic_plus_potential(asym):
    q, v = np.array([0.2, -0.4]), np.array([1.0, -0.5])
    T = 0.5 * v @ asym.mass_matrix(q) @ v
    V = asym.total_mass_kg * G * asym.com(q)[1]
    assert asym.energy(q, v) == pytest.approx(T + V, rel=1e-12)


def test_table_parameters():
    dip = lab.double_pendulum()
    assert (dip.nq, dip.nx) == (2, 4)
    assert dip.total_mass_kg == 70.0
    human = lab.double_pendulum(m1=25, m2=45, L1=0.9, L2=0.5)
    assert human.params.height_m == pytest.approx(1.4)
    biped = lab.planar_biped()
    assert biped.nq == 3
    assert biped.total_mass_kg == pytest.approx(10.4024 + 11.352 + 36.24)
    assert biped.params.links[2].inertia == pytest.approx(10.9458)
    assert lab.planar_biped(inertia="rod").params.links[0].inertia == pytest.approx(
        10.4024 * 0.3810**2 / 12
    )


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(m1=-1.0), "m1/L1.mass_kg"),
        (dict(m2=0.0), "m2/L2.mass_kg"),
        (dict(L1=float("nan")), "m1/L1.length_m"),
        (dict(c1=1.5), "com_frac"),
        (dict(I2=-3.0), "inertia_kgm2"),
        (dict(mass=3.0), "unknown parameter"),
    ],
)
def test_bad_parameters_name_the_parameter(kwargs, name):
    with pytest.raises(ValueError, match=name.replace(".", r"\.")) as err:
        lab.double_pendulum(**kwargs)
    if "unknown" not in name:
        assert "allowed" in str(err.value) or "must" in str(err.value)


def test_bad_link_index(fig4):
    with pytest.raises(ValueError, match=r"link = 2 .*\[-2, 1\]"):
        fig4.point(np.zeros(2), link=2)


def test_chain_needs_a_link():
    with pytest.raises(ValueError, match="at least one link"):
        ChainParams(links=())
    with pytest.raises(ValueError, match="g_mps2"):
        ChainParams(links=(Link(1.0, 1.0),), g_mps2=0.0)
