"""A simulated trial, whatever engine ran it: :class:`Trajectory`.

Every engine of :mod:`lab.sim.engines` returns one; ``meta["engine"]`` names the
engine.  :func:`frame_columns` writes the tidy, unit-suffixed columns of any result
sampled in time (a trajectory, an optimal motion), so that every such table spells
its columns the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd


def frame_columns(
    t, q, v, tau, cop, f_normal, f_tangent, com=None, info=None, every: int = 1
) -> dict[str, np.ndarray]:
    """Columns ``t_s, q<i>_rad, v<i>_radps, tau<i>_Nm, cop_m, f_normal_N, f_tangent_N``,
    then ``com_x_m, com_z_m`` (if ``com``, shape (n, 2), is given) and the ``info``
    arrays under their own names; every ``every``-th sample.  ``q, v, tau`` are
    (n, n_joints) arrays, the others (n,)."""
    sl = slice(None, None, every)
    cols: dict[str, np.ndarray] = {"t_s": t[sl]}
    for i in range(q.shape[1]):
        cols[f"q{i}_rad"] = q[sl, i]
    for i in range(v.shape[1]):
        cols[f"v{i}_radps"] = v[sl, i]
    for i in range(tau.shape[1]):
        cols[f"tau{i}_Nm"] = tau[sl, i]
    cols["cop_m"] = cop[sl]
    cols["f_normal_N"] = f_normal[sl]
    cols["f_tangent_N"] = f_tangent[sl]
    if com is not None:
        cols["com_x_m"] = com[sl, 0]
        cols["com_z_m"] = com[sl, 1]
    for k, val in (info or {}).items():
        cols[k] = val[sl]
    return cols


@dataclass
class Trajectory:
    """A simulated trial.  Arrays are indexed by recorded sample ``k`` at ``t[k]``
    (the state just after any impulse landing at ``t[k]``);
    ``monitor`` holds per-interval extremes over every simulation step (see
    :meth:`lab.core.failure.FailureCriteria.evaluate`); ``meta`` the trial's settings,
    ``meta["engine"]`` the engine that ran it."""

    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    tau: np.ndarray
    cop: np.ndarray
    f_normal: np.ndarray
    f_tangent: np.ndarray
    com: np.ndarray
    info: dict[str, np.ndarray]
    failure: str | None
    failure_time: float | None
    failure_detail: str = ""
    monitor: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def recovered(self) -> bool:
        return self.failure is None

    @property
    def x(self) -> np.ndarray:
        return np.hstack([self.q, self.v])

    def to_frame(self, every: int = 1) -> pd.DataFrame:
        """Tidy DataFrame, one row per (decimated) sample, unit-suffixed columns
        (:func:`frame_columns`)."""
        return pd.DataFrame(
            frame_columns(
                self.t,
                self.q,
                self.v,
                self.tau,
                self.cop,
                self.f_normal,
                self.f_tangent,
                self.com,
                self.info,
                every,
            )
        )
