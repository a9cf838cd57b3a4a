"""A continuous controller's law compiled for a stepping engine (a builder, like
:mod:`lab.sim.rollout`: symbols are created here and nowhere else in the engine).

``law_step(controller, dt, x0)`` compiles ``(q, v, z) -> (tau, z_next, info...)`` once:
``tau`` is the law at the start of the step (held over the step, as MuJoCo holds an
applied force), ``z_next`` the controller's internal state one step of ``dt`` later,
integrated by RK4 with the plant state held, in ``n`` equal sub-steps.  ``n`` follows
from the stiffness of ``z``: with ``rho`` the spectral radius of ``d zdot / d z`` at the
start state, each sub-step has ``h rho <= 1`` (RK4 is stable to ``h rho = 2.78`` on the
negative real axis and at ``h rho = 1`` its decay per step is within 2 % of
``exp(-h rho)``), so the CoP regulator's ``K_tau = 1e4`` at ``dt = 2e-4`` takes two
sub-steps and at ``dt = 1e-4`` one.
"""

from __future__ import annotations

import math
import weakref

import casadi as ca
import numpy as np

from lab.sim.rollout import compile_function

_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def z_substeps(controller, dt: float, x0: np.ndarray) -> int:
    """RK4 sub-steps per step of ``dt`` for the internal state (see the module doc)."""
    nz = int(controller.nz)
    if nz == 0:
        return 1
    store = _CACHE.setdefault(controller, {})
    if "jac" not in store:
        n = controller.model.nq
        x = ca.SX.sym("x", 2 * n)
        z = ca.SX.sym("z", nz)
        store["jac"] = ca.Function("dzdot_dz", [x, z], [ca.jacobian(controller.law(x, z).zdot, z)])
    jac = store["jac"]
    z0 = np.asarray(controller.initial_state(x0), dtype=float).ravel()
    rho = float(np.max(np.abs(np.linalg.eigvals(np.array(jac(x0, z0))))))
    return max(1, math.ceil(dt * rho - 1e-9))


def law_step(controller, dt: float, n_sub: int) -> tuple[ca.Function, list[str]]:
    """(Function ``(q, v, z) -> (tau, z_next, info_<name>...)``, info names), cached."""
    store = _CACHE.setdefault(controller, {})
    key = (float(dt), int(n_sub))
    if key not in store:
        store[key] = _build(controller, float(dt), int(n_sub))
    return store[key]


def _build(controller, dt: float, n_sub: int):
    n = controller.model.nq
    nz = int(controller.nz)
    q = ca.SX.sym("q", n)
    v = ca.SX.sym("v", n)
    z = ca.SX.sym("z", nz)
    x = ca.vertcat(q, v)
    law = controller.law(x, z)
    names = sorted(law.info)

    def zdot(zz):
        return controller.law(x, zz).zdot

    h = dt / n_sub
    zz = z
    for _ in range(n_sub):
        k1 = zdot(zz)
        k2 = zdot(zz + 0.5 * h * k1)
        k3 = zdot(zz + 0.5 * h * k2)
        k4 = zdot(zz + h * k3)
        zz = zz + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    fn = compile_function(
        "mujoco_law_step",
        [q, v, z],
        [law.tau, zz] + [law.info[k] for k in names],
        ["q", "v", "z"],
        ["tau", "z_next"] + [f"info_{k}" for k in names],
    )
    return fn, names
