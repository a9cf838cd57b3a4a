"""Disturbances: horizontal impulses and force pulses at a point of a link.

A disturbance only describes itself.  The simulator asks it for its per-step
horizontal force and impulse on a time grid (:meth:`per_step`) and applies them at
the point ``(link, at)``; a disturbance never reaches into the simulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lab.core.params import as_real, check_positive, check_range


def _check_point(link: int, at: float) -> None:
    if isinstance(link, bool) or not isinstance(link, (int, np.integer)):
        raise ValueError(f"link = {link!r} is not allowed: it must be an integer link index")
    check_range("at", at, 0.0, 1.0)


def _check_time(t: float) -> None:
    if not math.isfinite(as_real("t", t)) or t < 0:
        raise ValueError(f"t = {t!r} is not allowed: it must be a finite time >= 0 s")


def _overlap(n_steps: int, dt: float, t: float, duration: float) -> np.ndarray:
    """The time [s] of each step of ``dt`` that ``[t, t + duration)`` covers."""
    starts = np.arange(n_steps) * dt
    return np.clip(np.minimum(starts + dt, t + duration) - np.maximum(starts, t), 0.0, dt)


@dataclass(frozen=True)
class Impulse:
    """A horizontal impulse [N s] at fraction ``at`` of ``link`` (default: the middle
    of the top link, as in Section III) at time ``t``.  Positive toward +x (a push
    from behind).  ``pulse_s = None``: instantaneous, ``v+ = v + M^-1 J^T p``; a number
    [s]: a constant force ``magnitude_Ns / pulse_s`` over ``[t, t + pulse_s)`` (how a
    robot feels it: the ground reacts during the pulse)."""

    magnitude_Ns: float
    link: int = -1
    at: float = 0.5
    t: float = 0.0
    pulse_s: float | None = None

    def __post_init__(self) -> None:
        if not math.isfinite(as_real("magnitude_Ns", self.magnitude_Ns)):
            raise ValueError(
                f"magnitude_Ns = {self.magnitude_Ns!r} is not allowed: it must be finite"
            )
        _check_point(self.link, self.at)
        _check_time(self.t)
        if self.pulse_s is not None:
            check_positive("pulse_s", self.pulse_s)

    @property
    def impulse_Ns(self) -> float:
        return float(self.magnitude_Ns)

    def per_step(self, n_steps: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(force_N, impulse_Ns) per step.  Instantaneous: the impulse lands at the
        start of the step nearest to ``t``.  A pulse: the force over the steps it
        covers, a partly covered step getting the covered fraction (the total is exact)."""
        if self.pulse_s is not None:
            overlap = _overlap(n_steps, dt, self.t, self.pulse_s)
            force = self.magnitude_Ns / self.pulse_s * overlap / dt
            return force, np.zeros(n_steps)
        force = np.zeros(n_steps)
        impulse = np.zeros(n_steps)
        k = int(round(self.t / dt))
        if k < n_steps:
            impulse[k] = self.magnitude_Ns
        return force, impulse


@dataclass(frozen=True)
class Push:
    """A constant horizontal force [N] for ``duration_s`` from time ``t`` at fraction
    ``at`` of ``link`` (Table II: 205 N for 0.1 s).  Positive toward +x."""

    force_N: float
    duration_s: float
    link: int = -1
    at: float = 0.5
    t: float = 0.0

    def __post_init__(self) -> None:
        if not math.isfinite(as_real("force_N", self.force_N)):
            raise ValueError(f"force_N = {self.force_N!r} is not allowed: it must be finite")
        check_positive("duration_s", self.duration_s)
        _check_point(self.link, self.at)
        _check_time(self.t)

    @property
    def impulse_Ns(self) -> float:
        return float(self.force_N * self.duration_s)

    def per_step(self, n_steps: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(force_N, impulse_Ns) per step.  A step that the pulse covers in part gets
        the force times the covered fraction, so the total impulse is exact."""
        overlap = _overlap(n_steps, dt, self.t, self.duration_s)
        return self.force_N * overlap / dt, np.zeros(n_steps)


Disturbance = Impulse | Push


def from_description(d: dict) -> Impulse | Push:
    """The disturbance a case description names: ``{"kind": "impulse", "impulse_Ns",
    "link", "at_frac", "t_s"[, "pulse_s"]}`` or ``{"kind": "push", "force_N", "duration_s", "link",
    "at_frac", "t_s"}`` (as :mod:`lab.engine.plan` writes them)."""
    if d["kind"] == "impulse":
        return Impulse(
            d["impulse_Ns"], link=d["link"], at=d["at_frac"], t=d["t_s"], pulse_s=d.get("pulse_s")
        )
    if d["kind"] == "push":
        return Push(d["force_N"], d["duration_s"], link=d["link"], at=d["at_frac"], t=d["t_s"])
    raise ValueError(f"disturbance kind = {d['kind']!r} is not allowed: choose impulse or push")
