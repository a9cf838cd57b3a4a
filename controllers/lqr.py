"""Full-state LQR, Eq. (2): tau = -K_LQR [q; v].

The gains come from SciPy's Riccati solvers, called exactly as python-control's
``lqr`` and ``dlqr`` call them (python-control without slycot, as installed here):
the same numbers bit for bit (``tests/test_lqr.py`` checks it against
``control.lqr``), without importing ``scipy.signal``, which python-control pulls in
and which costs 1.5 to 2.5 s at every start of a process on this machine.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import scipy.linalg

from controllers.base import ContinuousController, Law
from controllers.registry import register

# Section III, Fig. 4: the paper's manually chosen weights.
Q_FIG4 = (1e4, 1e6, 1.0, 10.0)
R_FIG4 = (100.0, 100.0)


def _diag(name: str, values, size: int) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):  # not numbers, or ragged: the message below says
        arr = np.empty(0)
    if arr.ndim == 1 and arr.size == size:  # (another length: not a size x size diagonal)
        arr = np.diag(arr)
    if arr.shape != (size, size) or not np.isfinite(arr).all():
        raise ValueError(
            f"{name} = {values!r} is not allowed: it must be {size} diagonal weights or a "
            f"{size}x{size} matrix"
        )
    return arr


def lqr_weights(model, Q=None, R=None) -> tuple[np.ndarray, np.ndarray]:
    """Q and R as matrices; defaults are Fig. 4's for a double pendulum and the
    same pattern (1e4 on the ankle, 1e6 on the others, 1 and 10 on the rates) else."""
    n = model.nq
    if Q is None:
        Q = Q_FIG4 if n == 2 else (1e4,) + (1e6,) * (n - 1) + (1.0,) + (10.0,) * (n - 1)
    if R is None:
        R = (100.0,) * n
    Qm, Rm = _diag("Q", Q, model.nx), _diag("R", R, model.nu)
    # An LQR needs Q symmetric positive semidefinite and R symmetric positive definite
    # (R = [-1, 1] made a QP that OSQP refused with a bare error code: found by fuzzing).
    for name, W, given, strict in (("Q", Qm, Q, False), ("R", Rm, R, True)):
        lowest = np.linalg.eigvalsh((W + W.T) / 2).min()
        scale = 1e-12 * max(1.0, np.abs(W).max())  # rounding of a PSD matrix's zero eigenvalue
        if not np.allclose(W, W.T) or lowest < -scale or (strict and lowest <= 0):
            kind = "positive definite" if strict else "positive semidefinite"
            raise ValueError(f"{name} = {given!r} is not allowed: it must be symmetric {kind}")
    return Qm, Rm


def care_gain(A, B, Q, R) -> np.ndarray:
    """The continuous LQR gain ``K = R^-1 B' X``, ``X`` the stabilizing solution of
    ``A' X + X A - X B R^-1 B' X + Q = 0`` (``control.lqr``'s computation)."""
    X = scipy.linalg.solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ X)


def dare_gain(A, B, Q, R) -> tuple[np.ndarray, np.ndarray]:
    """The discrete LQR gain ``K = (B' P B + R)^-1 B' P A`` and ``P``, the stabilizing
    solution of ``P = A' P A - A' P B (B' P B + R)^-1 B' P A + Q`` (``control.dlqr``'s
    computation)."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return scipy.linalg.solve(B.T @ P @ B + R, B.T @ P @ A), P


def lqr_gain(model, Q=None, R=None) -> np.ndarray:
    """K of Eq. (2): :func:`care_gain` on ``model.linearize()``."""
    A, B = model.linearize()
    Qm, Rm = lqr_weights(model, Q, R)
    return care_gain(A, B, Qm, Rm)


@register("lqr")
class LQR(ContinuousController):
    """Eq. (2) with no constraint handling: the CoP goes where the torques send it."""

    kind = "continuous"
    nz = 0

    def __init__(self, model, Q=None, R=None):
        self.model = model
        self.K = lqr_gain(model, Q, R)

    def initial_state(self, x0):
        return np.zeros(0)

    def law(self, x, z) -> Law:
        return Law(tau=-ca.mtimes(ca.DM(self.K), x), zdot=ca.DM.zeros(0, 1))

    def control_numeric(self, x) -> np.ndarray:
        return -self.K @ np.asarray(x, dtype=float)
