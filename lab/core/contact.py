"""The foot as a body: what the MuJoCo engine needs beyond the chain's parameters.

The lab's own engine pins the ankle to the ground and judges a trial by the paper's
rule (the CoP of Eqs. (4)-(5) at the foot's edge, the normal force at zero).  The
MuJoCo engine stands the same chain on a box foot that can roll, slide and lift; this
dataclass declares that foot, its contact, how a push reaches it, and the limits of
the physics verdict (how far a foot may roll or slide and still count as balanced).
The heel and toe of the box are the failure criteria's ``foot_m``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from lab.core.params import as_real


def _positive(name: str, value, top: float = math.inf) -> float:
    v = as_real(name, value)
    if not (math.isfinite(v) and 0.0 < v <= top):
        bound = "" if math.isinf(top) else f" and <= {top:g}"
        raise ValueError(
            f"{name} = {value!r} is not allowed: it must be a finite number > 0{bound}"
        )
    return v


@dataclass(frozen=True)
class Contact:
    """The foot, its contact with the ground and the physics verdict's limits.

    * ``foot_mass_kg``: the foot box's mass [kg].
    * ``ankle_height_m``: the ankle joint's height above the sole [m].
    * ``foot_width_m``: the box's extent across the sagittal plane [m] (the chain is
      planar; the width only keeps the box from rolling sideways).
    * ``friction``: Coulomb coefficient between sole and ground.
    * ``timeconst_s`` / ``dampratio``: MuJoCo's contact softness (``solref``); the time
      constant must be at least two simulation steps.
    * ``pulse_s``: an :class:`~lab.core.disturbances.Impulse` acts as a constant force
      of ``impulse / pulse_s`` over this pulse [s] (an instantaneous velocity jump would
      skip the ground's reaction).
    * ``max_foot_pitch_rad``: the physics verdict's largest foot roll; past it the
      trial is lost by tipping.
    * ``max_slip_m``: the physics verdict's largest horizontal slide of the foot.
    """

    foot_mass_kg: float = 1.0
    ankle_height_m: float = 0.02
    foot_width_m: float = 0.1
    friction: float = 1.0
    timeconst_s: float = 0.002
    dampratio: float = 1.0
    pulse_s: float = 0.005
    max_foot_pitch_rad: float = 0.2
    max_slip_m: float = 0.05

    def __post_init__(self) -> None:
        _positive("foot_mass_kg", self.foot_mass_kg, 1e6)
        _positive("ankle_height_m", self.ankle_height_m, 10.0)
        _positive("foot_width_m", self.foot_width_m, 10.0)
        _positive("friction", self.friction, 100.0)
        _positive("timeconst_s", self.timeconst_s, 1.0)
        _positive("dampratio", self.dampratio, 100.0)
        _positive("pulse_s", self.pulse_s, 1.0)
        _positive("max_foot_pitch_rad", self.max_foot_pitch_rad, math.pi / 2)
        _positive("max_slip_m", self.max_slip_m, 10.0)

    def check_step(self, dt: float) -> None:
        """Refuse a contact time constant below two simulation steps of ``dt`` [s]."""
        if self.timeconst_s < 2.0 * dt:
            raise ValueError(
                f"timeconst_s = {self.timeconst_s!r} is not allowed with dt = {dt!r}: it must "
                f"be at least two simulation steps ({2.0 * dt:g} s)"
            )

    def as_dict(self) -> dict:
        return asdict(self)
