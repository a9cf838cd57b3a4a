"""Frozen physical parameters of planar serial chains.

Every constant carries its unit.  Derived values (total mass, default inertia) are
properties, never fields, so they cannot drift from the values they derive from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from lab.core.paper import paper_data

G_MPS2 = 9.81  # [m/s^2] gravity, the value the paper uses below Eq. (5)


def as_real(name: str, value) -> float:
    """``value`` (a real number, not a bool or a string) as float, or raise
    ``ValueError`` naming the parameter."""
    if isinstance(value, (bool, str, bytes)):
        raise ValueError(f"{name} = {value!r} is not allowed: it must be a number")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} = {value!r} is not allowed: it must be a number") from None


def check_positive(name: str, value: float) -> float:
    """Return ``value`` as float, or raise ``ValueError`` naming the parameter."""
    v = as_real(name, value)
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} = {value!r} is not allowed: it must be a finite number > 0")
    return v


def check_foot(name: str, value) -> tuple[float, float]:
    """``value`` as a ``(lo, hi)`` pair of floats with ``lo < 0 < hi`` (an interval about
    the ankle: the foot, in metres), or raise ``ValueError`` naming the parameter."""
    try:
        lo, hi = (as_real(name, f) for f in value)
    except (TypeError, ValueError):
        lo = hi = math.nan  # not two numbers: the message below says what is needed
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < 0.0 < hi):
        raise ValueError(
            f"{name} = {value!r} is not allowed: it must be (lo, hi) with lo < 0 < hi [m] "
            "(the ankle sits over the foot)"
        )
    return lo, hi


def check_range(name: str, value: float, lo: float, hi: float) -> float:
    v = as_real(name, value)
    if not math.isfinite(v) or not lo <= v <= hi:
        raise ValueError(f"{name} = {value!r} is not allowed: it must lie in [{lo}, {hi}]")
    return v


# The stated limit on every joint above the ankle, shared by the recoverability bound,
# its planner and the controllers that respect it (2.5x the 400 N m copr uses at most).
HIP_TORQUE_LIMIT_NM = 1000.0  # [N m]


# Bounds on a link, far beyond any body this lab models: a value past them is a slip
# (of units, of a digit), and far past them the model's terms overflow (L = 1e300 m).
MAX_LINK_MASS_KG = 1e6  # [kg]
MAX_LINK_LENGTH_M = 1e3  # [m]


@dataclass(frozen=True)
class Link:
    """One rigid link of a planar chain.

    ``com_frac`` is the centre of mass position along the link, as a fraction of its
    length measured from the joint at its base.  ``inertia_kgm2`` is the inertia about
    the centre of mass; ``None`` means a uniform rod, m L^2 / 12.
    """

    mass_kg: float
    length_m: float
    com_frac: float = 0.5
    inertia_kgm2: float | None = None
    name: str = ""

    def __post_init__(self) -> None:
        label = self.name or "link"
        for key, top in (("mass_kg", MAX_LINK_MASS_KG), ("length_m", MAX_LINK_LENGTH_M)):
            value = getattr(self, key)
            if not 0.0 < check_positive(f"{label}.{key}", value) <= top:
                raise ValueError(
                    f"{label}.{key} = {value!r} is not allowed: it must lie in (0, {top:g}]"
                )
        check_range(f"{label}.com_frac", self.com_frac, 0.0, 1.0)
        if self.inertia_kgm2 is not None:
            v = as_real(f"{label}.inertia_kgm2", self.inertia_kgm2)
            if not math.isfinite(v) or v < 0.0:
                raise ValueError(
                    f"{label}.inertia_kgm2 = {self.inertia_kgm2!r} is not allowed: "
                    "it must be a finite number >= 0 (or None for a uniform rod)"
                )

    @property
    def inertia(self) -> float:
        """[kg m^2] inertia about the centre of mass."""
        if self.inertia_kgm2 is None:
            return self.mass_kg * self.length_m**2 / 12.0
        return float(self.inertia_kgm2)


@dataclass(frozen=True)
class ChainParams:
    """A planar serial chain standing on a massless flat foot; ankle at the origin."""

    links: tuple[Link, ...]
    g_mps2: float = G_MPS2
    name: str = "chain"
    meta: dict = field(default_factory=dict, compare=False, hash=False)

    def __post_init__(self) -> None:
        if len(self.links) < 1:
            raise ValueError("links = () is not allowed: a chain needs at least one link")
        check_positive("g_mps2", self.g_mps2)

    @property
    def n(self) -> int:
        return len(self.links)

    @property
    def total_mass_kg(self) -> float:
        return sum(link.mass_kg for link in self.links)

    @property
    def height_m(self) -> float:
        return sum(link.length_m for link in self.links)

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "g_mps2": self.g_mps2,
            "links": [
                {
                    "name": link.name,
                    "mass_kg": link.mass_kg,
                    "length_m": link.length_m,
                    "com_frac": link.com_frac,
                    "inertia_kgm2": link.inertia,
                }
                for link in self.links
            ],
        }


def double_pendulum_params(
    m1: float = 35.0, m2: float = 35.0, L1: float = 1.0, L2: float = 1.0, **kw
) -> ChainParams:
    """Fig. 4 by default (35 kg, 35 kg, 1 m, 1 m, uniform rods); Table II with
    ``m1=25, m2=45, L1=0.9, L2=0.5``.  Optional ``c1, c2`` (com fractions) and
    ``I1, I2`` (inertias about the com, kg m^2)."""
    allowed = {"c1", "c2", "I1", "I2", "name"}
    unknown = set(kw) - allowed
    if unknown:
        raise ValueError(
            f"unknown parameter(s) {sorted(unknown)} for double_pendulum; "
            f"allowed: m1, m2, L1, L2, {', '.join(sorted(allowed))}"
        )
    return ChainParams(
        links=(
            Link(m1, L1, kw.get("c1", 0.5), kw.get("I1"), name="m1/L1"),
            Link(m2, L2, kw.get("c2", 0.5), kw.get("I2"), name="m2/L2"),
        ),
        name=kw.get("name", "double_pendulum"),
    )


# Table III of the paper (the CMU lab biped): tibia, femur, torso.  The table gives
# one inertia per link and no reference point.  We read it as the inertia about the
# link's centre of mass, with the centre of mass mid-link; that is 4.54x (tibia),
# 4.52x (femur) and 9.07x (torso) a uniform rod's m L^2 / 12 (read about the base
# joint instead, 1.13x, 1.13x and 2.27x a rod's m L^2 / 3).  ``inertia='rod'``
# selects uniform rods instead, so the effect of the reading can be measured.
def _table_iii() -> tuple[tuple[str, float, float, float], ...]:
    """(name, mass [kg], length [m], inertia [kg m^2]) per link, from data/paper.toml."""
    t = paper_data()["table_III"]
    return tuple(zip(t["links"], t["mass_kg"], t["length_m"], t["inertia_kgm2"], strict=True))


TABLE_III = _table_iii()


def planar_biped_params(inertia: str = "table", com_frac: float = 0.5) -> ChainParams:
    """Table III: tibia, femur, torso.  ``inertia='table'`` reads Table III's inertias
    as about each link's centre of mass; ``inertia='rod'`` uses uniform rods instead."""
    if inertia not in ("table", "rod"):
        raise ValueError(f"inertia = {inertia!r} is not allowed: choose 'table' or 'rod'")
    links = tuple(
        Link(m, L, com_frac, I if inertia == "table" else None, name=name)
        for name, m, L, I in TABLE_III
    )
    return ChainParams(links=links, name="planar_biped")
