"""One trial, checked: what :func:`lab.simulate` hands to an engine.

:func:`lab.simulate` validates its arguments once and builds a :class:`Trial`; each
engine of :mod:`lab.sim.engines` turns it into a :class:`~lab.sim.trajectory.Trajectory`
with ``run(trial)``.  An engine reads only these fields (and what :attr:`Trial.timing`
and :meth:`Trial.channels` derive from them), so every engine sees the same start
state, disturbances, criteria, timing model and imperfections.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lab.core.contact import Contact
from lab.core.disturbances import Impulse
from lab.core.failure import FailureCriteria
from lab.sim.sampling import Timing, timing


@dataclass(frozen=True, eq=False)
class Trial:
    """A checked trial.

    * ``model`` / ``controller``: the simulated plant and the controller (built on its
      own, possibly nominal, model).
    * ``disturbances``: a tuple of :class:`~lab.core.disturbances.Impulse` and
      :class:`~lab.core.disturbances.Push` (possibly empty).
    * ``t_final`` [s], ``dt`` [s] (the fixed step), ``n_steps = t_final / dt``,
      ``record_dt`` [s] (the asked record interval, before rounding to whole steps).
    * ``x0``: the start state ``[q; v]`` (upright rest unless given).
    * ``criteria``: the paper's failure rule; ``stop_on_failure``: a sampled trial may
      end at the period in which it fails.
    * ``sensing`` / ``actuation`` / ``latency``: imperfections and the timing model
      (:mod:`lab.sim.imperfections`), ``latency`` already checked.
    * ``engine``: the engine's name; ``contact``: the foot of engines that have one.
    * ``timing`` (derived, checked on construction): the control period, latency and
      command queue (:func:`lab.sim.sampling.timing`).
    """

    model: Any
    controller: Any
    disturbances: tuple
    t_final: float
    dt: float
    n_steps: int
    x0: np.ndarray
    criteria: FailureCriteria
    record_dt: float
    sensing: Any
    actuation: Any
    latency: str | float
    stop_on_failure: bool
    engine: str = "lab"
    contact: Contact = Contact()
    timing: Timing = field(init=False)

    def __post_init__(self) -> None:
        # the control period, latency and command queue, checked once for every engine
        args = (self.x0, self.dt, self.latency, self.sensing, self.actuation)
        object.__setattr__(self, "timing", timing(self.model, self.controller, *args))

    def channels(self):
        """``(W, at, fx, p)``: the disturbances as per-step channels, one per disturbance
        (a zero impulse when there is none).  ``W`` (nq, n_ch) selects each one's link,
        ``at`` its point along it, ``fx`` / ``p`` (n_ch, n_steps) the force [N] and the
        impulse [N s] of every step (:meth:`lab.core.disturbances.Impulse.per_step`)."""
        ds = self.disturbances or (Impulse(0.0),)
        n_ch = len(ds)
        W = np.zeros((self.model.nq, n_ch))
        at = np.zeros(n_ch)
        fx = np.zeros((n_ch, self.n_steps))
        p = np.zeros((n_ch, self.n_steps))
        for c, d in enumerate(ds):
            W[self.model.check_link(d.link), c] = 1.0
            at[c] = d.at
            fx[c], p[c] = d.per_step(self.n_steps, self.dt)
        return W, at, fx, p
