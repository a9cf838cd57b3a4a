"""The controller interface: two kinds, one small protocol each.

* A **continuous** controller writes its law as CasADi expressions of the plant
  state ``x = [q; v]`` and its own internal state ``z``: ``law(x, z) -> Law(tau,
  zdot, info)``.  The simulator compiles the whole closed loop into one rollout, so
  such a controller costs nothing per step beyond the compiled arithmetic.  The law
  receives expressions from the simulator's builder and combines them with the
  model's compiled Functions and CasADi operations; it creates no symbols itself.
* A **sampled** controller is Python: ``control(t, x) -> Command(u, info)`` at its
  own ``period_s``; the simulator holds ``u`` (zero-order hold) between samples and
  records ``info`` (solve time, solver status, ...).

Neither kind owns a simulator or writes files.

Both share one optional method, :meth:`Controller.default_trial`: the start state
and failure criteria a generic trial of the controller needs when the lab's defaults
(upright rest, :class:`lab.core.failure.FailureCriteria`) do not suit it.  A class
that subclasses its protocol explicitly inherits the default (``None``: the lab's
defaults suit it), so callers write ``ctrl.default_trial() or {}`` and never look the
method up by name.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Command:
    """What a sampled controller returns: joint torques ``u`` [N m] and an info
    mapping of numbers the simulator records per sample."""

    u: np.ndarray
    info: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Law:
    """What a continuous controller's ``law`` returns, as CasADi expressions: the
    joint torques, the derivative of the internal state, and named signals."""

    tau: Any
    zdot: Any
    info: Mapping[str, Any] = field(default_factory=dict)


@runtime_checkable
class Controller(Protocol):
    """What both kinds share: ``kind``, the ``model`` they control, and the optional
    :meth:`default_trial`."""

    kind: str
    model: Any

    def default_trial(self) -> dict | None:
        """Keywords of :func:`lab.simulate` (``x0``, ``criteria``) that a generic trial
        of this controller needs beyond the lab's defaults, or ``None`` (this default:
        upright rest and the lab's failure criteria suit it)."""
        return None


@runtime_checkable
class ContinuousController(Controller, Protocol):
    kind: str  # "continuous"
    model: Any
    nz: int

    def initial_state(self, x0: np.ndarray) -> np.ndarray: ...

    def law(self, x, z) -> Law: ...


@runtime_checkable
class SampledController(Controller, Protocol):
    kind: str  # "sampled"
    model: Any
    period_s: float

    def reset(self, x0: np.ndarray) -> None: ...

    def control(self, t: float, x: np.ndarray) -> Command: ...


def split_state(x, nq: int):
    """(q, v) from x = [q; v]; works on numpy arrays and CasADi expressions."""
    return x[:nq], x[nq : 2 * nq]
