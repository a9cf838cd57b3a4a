"""Full-state LQR, Eq. (2): tau = -K_LQR [q; v], with gains from python-control."""

from __future__ import annotations

import casadi as ca
import control
import numpy as np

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


def lqr_gain(model, Q=None, R=None) -> np.ndarray:
    """K of Eq. (2) from ``control.lqr`` on ``model.linearize()``."""
    A, B = model.linearize()
    Qm, Rm = lqr_weights(model, Q, R)
    K, _, _ = control.lqr(A, B, Qm, Rm)
    return np.asarray(K)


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
