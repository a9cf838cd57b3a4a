"""CasADi builders of planar serial chains, compiled once into named Functions.

This module (with :mod:`lab.sim.rollout`, which compiles closed loops) is the only place
where CasADi symbols are created.  Everything else calls the compiled Functions and
gets numpy arrays back, or calls them on expressions handed to it by a builder.

Conventions (see the README's diagram)::

    x forward, z up; the ankle is at the origin, on a massless flat foot.
    q[0]  angle of link 1 from vertical, positive when its top moves toward +x;
    q[i]  angle of link i relative to link i-1, in the same sense;
    tau[i] torque of joint i on link i, positive in the sense of q[i];
    x = [q; v],  v = dq/dt.

With that sense, the foot's moment balance about the ankle gives the centre of
pressure ``x_cop = -tau[0] / F_normal``: the paper's Eq. (5), ``A tau / (B + C tau)``,
holds with ``A = -e_1^T`` (the paper does not state its sign convention; ours puts
the CoP under the centre of mass in a static forward lean, where the ankle torque
holding the lean is negative).
"""

from __future__ import annotations

import importlib
import tomllib
from dataclasses import dataclass
from types import MappingProxyType, SimpleNamespace

import casadi as ca
import numpy as np

from lab.core.paper import paper_data
from lab.core.params import ChainParams, double_pendulum_params, planar_biped_params


def _link_frames(params: ChainParams, q):
    """Absolute angles and base points of every link, as CasADi expressions."""
    phi, base = [], [ca.vertcat(0, 0)]
    angle = 0
    for i, link in enumerate(params.links):
        angle = angle + q[i]
        phi.append(angle)
        axis = ca.vertcat(ca.sin(angle), ca.cos(angle))
        base.append(base[-1] + link.length_m * axis)
    return phi, base


def _build_functions(params: ChainParams) -> dict[str, ca.Function]:
    n = params.n
    q = ca.SX.sym("q", n)
    v = ca.SX.sym("v", n)
    tau = ca.SX.sym("tau", n)
    q_ext = ca.SX.sym("Q_ext", n)
    at = ca.SX.sym("at")
    m_tot = params.total_mass_kg
    g = params.g_mps2

    phi, base = _link_frames(params, q)

    # --- kinetic and potential energy (Lagrangian form of Eq. (1)) ---------------
    T = 0
    V = 0
    com_sum = ca.vertcat(0, 0)
    for i, link in enumerate(params.links):
        axis = ca.vertcat(ca.sin(phi[i]), ca.cos(phi[i]))
        c = base[i] + link.com_frac * link.length_m * axis
        dc = ca.jtimes(c, q, v)
        dphi = ca.jtimes(phi[i], q, v)
        T += 0.5 * link.mass_kg * ca.dot(dc, dc) + 0.5 * link.inertia * dphi**2
        V += link.mass_kg * g * c[1]
        com_sum += link.mass_kg * c
    M = ca.hessian(T, v)[0]
    M = 0.5 * (M + M.T)
    # N(q, v) = d/dt(dT/dv) - M dv/dt - dT/dq + dV/dq   (Coriolis, centrifugal, gravity)
    Mv = ca.mtimes(M, v)
    N = ca.mtimes(ca.jacobian(Mv, q), v) - ca.gradient(T, q) + ca.gradient(V, q)
    Minv = ca.inv(M)
    a = ca.solve(M, tau + q_ext - N)  # Eq. (1): M dv/dt = tau - N (+ external)

    # --- centre of mass and its Jacobians (Eq. (3)) -----------------------------
    com = com_sum / m_tot
    Jx = ca.jacobian(com[0], q)
    Jz = ca.jacobian(com[1], q)
    dJx_v = ca.mtimes(ca.jacobian(ca.mtimes(Jx, v), q), v)  # dJx/dt v
    dJz_v = ca.mtimes(ca.jacobian(ca.mtimes(Jz, v), q), v)
    dcom = ca.vertcat(ca.mtimes(Jx, v), ca.mtimes(Jz, v))

    # --- ground reaction and centre of pressure (Eq. (5)) -----------------------
    a0 = ca.solve(M, tau - N)  # no external force: what the controller's Eq. (5) sees
    A = ca.DM.zeros(1, n)
    A[0] = -1.0  # x_cop = -tau_ankle / F_normal in our sign convention (see module doc)
    B = m_tot * (dJz_v - ca.mtimes(Jz, ca.mtimes(Minv, N)) + g)
    C = m_tot * ca.mtimes(Jz, Minv)
    F = B + ca.mtimes(C, tau)  # F_normal = m (z_cm'' + g)
    cop = ca.mtimes(A, tau) / F
    # The true ground reaction while a push f_ext acts (generalized force Q_ext):
    # the foot carries m a_cm - f_ext - m g, and its moment balance still gives
    # x_cop = -tau0 / f_z.  This is what the simulator records.
    f_ext = ca.SX.sym("f_ext", 2)
    a_ext = ca.solve(M, tau + q_ext - N)
    f_x_true = m_tot * (dJx_v + ca.mtimes(Jx, a_ext)) - f_ext[0]
    f_z_true = m_tot * (dJz_v + ca.mtimes(Jz, a_ext) + g) - f_ext[1]
    cop_true = -tau[0] / f_z_true

    # --- CoP dynamics (Eq. (8)): dx_cop/dt = D + E u, u = dtau/dt ----------------
    # B and C tau are differentiated along the motion: q' = v, v' = a0(q, v, tau).
    dB = ca.jtimes(B, q, v) + ca.jtimes(B, v, a0)
    dC_tau = ca.jtimes(ca.mtimes(C, tau), q, v)  # tau held: its rate is in E u
    A_tau = ca.mtimes(A, tau)
    D = -((dB + dC_tau) * A_tau) / F**2
    E = (F * A - A_tau * C) / F**2

    # --- ankle torque that keeps the CoP in [cop_min, cop_max] (for lqr_sat) -----
    # x_cop = -tau0 / (B' + C0 tau0) with B' = B + sum_{j>0} C_j tau_j.  The map is
    # monotonic in tau0 while 1 + C0 x_cop > 0 (C ~ 0 near upright), so each edge of
    # the foot gives one bound on tau0.
    cop_min = ca.SX.sym("cop_min")
    cop_max = ca.SX.sym("cop_max")
    B_rest = B + ca.mtimes(C[1:], tau[1:]) if n > 1 else B
    tau0_at_min = -cop_min * B_rest / (1 + cop_min * C[0])
    tau0_at_max = -cop_max * B_rest / (1 + cop_max * C[0])
    lo = ca.fmin(tau0_at_min, tau0_at_max)
    hi = ca.fmax(tau0_at_min, tau0_at_max)

    fns = {
        "M": ca.Function("M", [q], [M], ["q"], ["M"]),
        "N": ca.Function("N", [q, v], [N], ["q", "v"], ["N"]),
        "forward_dynamics": ca.Function(
            "forward_dynamics", [q, v, tau, q_ext], [a], ["q", "v", "tau", "Q_ext"], ["a"]
        ),
        "com": ca.Function(
            "com",
            [q, v],
            [com, dcom, Jx, Jz, dJx_v, dJz_v],
            ["q", "v"],
            ["com", "dcom", "Jx", "Jz", "dJx_v", "dJz_v"],
        ),
        "grf": ca.Function(
            "grf",
            [q, v, tau, q_ext, f_ext],
            [f_x_true, f_z_true],
            ["q", "v", "tau", "Q_ext", "f_ext"],
            ["f_x", "f_z"],
        ),
        "cop_terms": ca.Function("cop_terms", [q, v], [A, B, C], ["q", "v"], ["A", "B", "C"]),
        "cop": ca.Function("cop", [q, v, tau], [cop], ["q", "v", "tau"], ["cop"]),
        "cop_rate_terms": ca.Function(
            "cop_rate_terms", [q, v, tau], [D, E, F], ["q", "v", "tau"], ["D", "E", "F"]
        ),
        "ankle_range": ca.Function(
            "ankle_range",
            [q, v, tau, cop_min, cop_max],
            [lo, hi],
            ["q", "v", "tau", "cop_min", "cop_max"],
            ["lo", "hi"],
        ),
        "energy": ca.Function("energy", [q, v], [T, V, T + V], ["q", "v"], ["T", "V", "E"]),
        "joints": ca.Function("joints", [q], [ca.horzcat(*base)], ["q"], ["P"]),
        "outputs": ca.Function(
            "outputs",
            [q, v, tau, q_ext, f_ext],
            [cop_true, f_z_true, f_x_true, com],
            ["q", "v", "tau", "Q_ext", "f_ext"],
            ["cop", "f_normal", "f_tangent", "com"],
        ),
    }
    for i, link in enumerate(params.links):
        axis = ca.vertcat(ca.sin(phi[i]), ca.cos(phi[i]))
        p = base[i] + at * link.length_m * axis
        J = ca.jacobian(p, q)
        fns[f"point{i}"] = ca.Function(
            f"point{i}",
            [q, v, at],
            [p, ca.mtimes(J, v), J, ca.mtimes(ca.jacobian(ca.mtimes(J, v), q), v)],
            ["q", "v", "at"],
            ["p", "dp", "J", "dJ_v"],
        )

    # Linearization about upright rest (used by LQR design, Section III).
    x = ca.vertcat(q, v)
    f = ca.vertcat(v, a)
    zero = {"q": np.zeros(n), "v": np.zeros(n), "tau": np.zeros(n), "Q_ext": np.zeros(n)}
    lin = ca.Function("lin", [q, v, tau, q_ext], [ca.jacobian(f, x), ca.jacobian(f, tau)])
    A_lin, B_lin = lin(zero["q"], zero["v"], zero["tau"], zero["Q_ext"])
    fns["linearization"] = ca.Function("linearization", [], [A_lin, B_lin], [], ["A", "B"])
    return fns


@dataclass(frozen=True, eq=False)
class Model:
    """A planar chain on a flat foot, holding its compiled CasADi Functions.

    ``model.fn.<name>`` are the named Functions (``M, N, forward_dynamics, com, grf,
    cop_terms, cop, cop_rate_terms, ankle_range, energy, joints, outputs, point<i>,
    linearization``); they accept numbers or CasADi expressions.  The methods below
    are their numeric faces and return numpy arrays.  ``engines`` names the simulation
    engines (:data:`lab.sim.engines.ENGINES`) that can run it: a planar chain runs in
    the lab's own and in MuJoCo.
    """

    params: ChainParams
    fn: SimpleNamespace
    engines: tuple[str, ...] = ("lab", "mujoco")

    @property
    def name(self) -> str:
        return self.params.name

    @property
    def nq(self) -> int:
        return self.params.n

    @property
    def nu(self) -> int:
        return self.params.n

    @property
    def nx(self) -> int:
        return 2 * self.params.n

    @property
    def total_mass_kg(self) -> float:
        return self.params.total_mass_kg

    @property
    def g(self) -> float:
        return self.params.g_mps2

    def check_link(self, link: int) -> int:
        """Normalise a link index (negative counts from the top), or raise."""
        n = self.nq
        if not isinstance(link, (int, np.integer)) or not -n <= link < n:
            raise ValueError(
                f"link = {link!r} is not allowed: this {self.name} has {n} links, "
                f"so link must be an integer in [{-n}, {n - 1}]"
            )
        return int(link) % n

    # --- numeric faces --------------------------------------------------------
    def mass_matrix(self, q) -> np.ndarray:
        """M(q) of Eq. (1), (nq, nq)."""
        return np.array(self.fn.M(q))

    def bias(self, q, v) -> np.ndarray:
        """N(q, v) of Eq. (1): Coriolis, centrifugal and gravity terms, (nq,)."""
        return np.array(self.fn.N(q, v)).ravel()

    def forward_dynamics(self, q, v, tau, Q_ext=None) -> np.ndarray:
        """dv/dt = M^-1 (tau + Q_ext - N), Eq. (1)."""
        Q_ext = np.zeros(self.nq) if Q_ext is None else Q_ext
        return np.array(self.fn.forward_dynamics(q, v, tau, Q_ext)).ravel()

    def com(self, q) -> np.ndarray:
        """(x, z) of the centre of mass [m]."""
        return np.array(self.fn.com(q, np.zeros(self.nq))[0]).ravel()

    def com_jacobians(self, q, v=None) -> dict[str, np.ndarray]:
        v = np.zeros(self.nq) if v is None else v
        out = self.fn.com(q=q, v=v)
        return {k: np.array(val).squeeze() for k, val in out.items()}

    def point(self, q, link: int = -1, at: float = 0.5, v=None) -> dict[str, np.ndarray]:
        """Position ``p``, velocity ``dp``, Jacobian ``J`` and ``dJ_v`` of a point at
        fraction ``at`` of ``link`` (0 at its base joint, 1 at its tip)."""
        i = self.check_link(link)
        v = np.zeros(self.nq) if v is None else v
        out = getattr(self.fn, f"point{i}")(q=q, v=v, at=at)
        return {k: np.array(val) if k == "J" else np.array(val).ravel() for k, val in out.items()}

    def grf(self, q, v, tau, Q_ext=None, f_ext=(0.0, 0.0)) -> tuple[float, float]:
        """Horizontal and normal ground reaction force [N] on the foot, with an
        optional external force ``f_ext`` whose generalized force is ``Q_ext``."""
        Q_ext = np.zeros(self.nq) if Q_ext is None else Q_ext
        fx, fz = self.fn.grf(q, v, tau, Q_ext, f_ext)
        return float(fx), float(fz)

    def cop(self, q, v, tau) -> float:
        """x of the centre of pressure [m], Eq. (5)."""
        return float(self.fn.cop(q, v, tau))

    def energy(self, q, v) -> float:
        """Total mechanical energy T + V [J]."""
        return float(self.fn.energy(q, v)[2])

    def joints(self, q) -> np.ndarray:
        """(2, nq + 1) positions of the ankle, each joint and the top of the chain."""
        return np.array(self.fn.joints(q))

    def linearize(self) -> tuple[np.ndarray, np.ndarray]:
        """(A, B), continuous time, about upright rest: d[q; v]/dt = A x + B tau."""
        out = self.fn.linearization.call({})
        return np.array(out["A"]), np.array(out["B"])


def build_model(params: ChainParams) -> Model:
    """Build and compile a chain model.  Every model in the lab comes from here."""
    return Model(params=params, fn=SimpleNamespace(**MappingProxyType(_build_functions(params))))


def double_pendulum(m1=35.0, m2=35.0, L1=1.0, L2=1.0, **kw) -> Model:
    """The double inverted pendulum: Fig. 4 by default, Table II with
    ``m1=25, m2=45, L1=0.9, L2=0.5``."""
    return build_model(double_pendulum_params(m1, m2, L1, L2, **kw))


def planar_biped(**kw) -> Model:
    """The 3-link planar biped of Table III (tibia, femur, torso)."""
    return build_model(planar_biped_params(**kw))


# --- the model registry: every builder and alias the lab knows, written once ------------

# A builder name -> its parameter function; the model is ``build_model(params)``.
MODEL_PARAMS = {
    "double_pendulum": double_pendulum_params,
    "planar_biped": planar_biped_params,
}


# Robots that are not chains: name -> (module, function) building them (MuJoCo only;
# imported on first use, so the planar lab never loads a robot's description).
ROBOTS = {
    "talos": ("lab.core.humanoid", "talos"),
}


def _table_ii_params() -> dict:
    t = paper_data()["table_II"]
    return {"m1": t["m1_kg"], "m2": t["m2_kg"], "L1": t["L1_m"], "L2": t["L2_m"]}


# Short names for the models of the paper: alias -> (builder, parameters).
MODEL_ALIASES = {
    "fig4": ("double_pendulum", {}),
    "table2": ("double_pendulum", _table_ii_params()),
    "biped": ("planar_biped", {}),
}


def model_params(builder: str, params: dict | None = None) -> ChainParams:
    """The :class:`ChainParams` of model ``builder`` (a name of :data:`MODEL_PARAMS`)."""
    if builder in ROBOTS:
        raise ValueError(
            f"model builder = {builder!r} is not allowed here: it is a robot of the MuJoCo "
            "engine (lab.core.models.make_model builds it), not a chain with ChainParams"
        )
    if builder not in MODEL_PARAMS:
        raise ValueError(
            f"model builder = {builder!r} is not allowed: choose one of {', '.join(MODEL_PARAMS)}"
            f" (or an alias: {', '.join(MODEL_ALIASES)})"
        )
    return MODEL_PARAMS[builder](**(params or {}))


def make_model(builder: str, params: dict | None = None) -> Model:
    """Model ``builder`` built with ``params``: ``make_model("double_pendulum", {"m1": 30})``;
    a robot of :data:`ROBOTS` (``make_model("talos")``) takes no parameters."""
    if builder in ROBOTS:
        if params:
            raise ValueError(
                f"model params = {params!r} are not allowed for the robot {builder!r}: "
                "it takes none"
            )
        module, name = ROBOTS[builder]
        return getattr(importlib.import_module(module), name)()
    return build_model(model_params(builder, params))


def parse_model(text: str) -> tuple[str, dict]:
    """``fig4``, ``table2``, ``biped``, or ``BUILDER[:k=v,...]`` -> (builder, params).
    Values are read as TOML (numbers, booleans, strings)."""
    name, _, rest = text.partition(":")
    builder, params = MODEL_ALIASES.get(name, (name, {}))
    params = {**params, **parse_assignments([p for p in rest.split(",") if p], "--model parameter")}
    if builder not in MODEL_PARAMS and builder not in ROBOTS:
        model_params(builder)  # the error that names the choices
    return builder, params


def parse_assignments(items, what: str) -> dict:
    """``["k=v", ...]`` -> ``{k: value}``, each value read by :func:`parse_value`."""
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"{what} {item!r} is not allowed: write NAME=VALUE")
        out[key.strip()] = parse_value(value.strip())
    return out


def parse_value(text: str):
    """A value written on a command line, read as TOML (numbers, lists, booleans), else
    the string itself."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text
