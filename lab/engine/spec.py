"""The declared study as frozen dataclasses: what :func:`lab.engine.study.load` returns.

One dataclass per section of a study file (docs/study-schema.md has every key and
its default); :class:`Study` holds them.  ``Params`` is a table of keywords frozen
into sorted-by-declaration pairs, so that a study is hashable; :func:`params_dict`
thaws it into plain JSON-able values.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from lab.core.failure import FailureCriteria
from lab.core.models import MODEL_PARAMS

# The lab's standard trial length [s]: failure "not back at upright rest by t_final"
# depends on it, so a study that changes it must say why (``[simulation] note``).
STANDARD_T_FINAL_S = 5.0

MODEL_BUILDERS = tuple(MODEL_PARAMS)
DISTURBANCE_KINDS = ("impulse", "push")
PLOT_KINDS = ("bars", "response", "compare", "sweep", "push_map", "ranking", "animation")
# [simulation] criterion: the paper's rule (CoP at the foot's edge, normal force at
# zero), or the MuJoCo engine's physics verdict (fell, tipped, slid: trajectory.meta["physics"])
CRITERIA = ("rule", "physics")

Params = tuple[tuple[str, Any], ...]


def freeze(value):
    """TOML value -> hashable: lists become tuples, tables become sorted pairs."""
    if isinstance(value, list):
        return tuple(freeze(v) for v in value)
    if isinstance(value, dict):
        return tuple((k, freeze(v)) for k, v in value.items())
    return value


def thaw(value):
    """Params -> plain JSON-able values (tuples become lists)."""
    if isinstance(value, tuple):
        return [thaw(v) for v in value]
    return value


def params_dict(params: Params) -> dict[str, Any]:
    """A Params tuple as a plain dict of JSON-able values (lists, numbers, strings)."""
    return {k: thaw(v) for k, v in params}


# --- dataclasses -----------------------------------------------------------------


@dataclass(frozen=True)
class ModelSpec:
    """``[model]``: a builder of :mod:`lab.core.models` and its parameters."""

    builder: str = "double_pendulum"
    params: Params = ()


@dataclass(frozen=True)
class ControllerSpec:
    """One ``[[controller]]`` entry (after expanding its ``sweep``)."""

    name: str
    variant: str = "default"
    params: Params = ()
    paper: str | None = None  # key into data/paper.toml [max_impulse.*]
    world: WorldSpec | None = None  # the [[world]] it runs in; None: [simulation]'s


@dataclass(frozen=True)
class WorldSpec:
    """One ``[[world]]`` entry: the engine a controller runs in and the verdict that
    judges it (``[simulation] engine`` and ``criterion`` for this world)."""

    engine: str = "lab"
    criterion: str = "rule"

    @property
    def label(self) -> str:
        return f"{self.engine} {self.criterion}"


@dataclass(frozen=True)
class DisturbanceSpec:
    """``[disturbance]``: where the push acts and its magnitudes.

    ``impulse_Ns`` is the grid of impulse magnitudes for an impulse study (or empty
    when ``[search]`` finds the magnitude); a push study has ``force_N`` x
    ``duration_s``."""

    kind: str = "impulse"
    link: int = -1
    at_frac: float = 0.5
    t_s: float = 0.0
    impulse_Ns: tuple[float, ...] = ()
    force_N: tuple[float, ...] = ()
    duration_s: tuple[float, ...] = ()
    points: tuple[tuple[int, float], ...] = ()  # several (link, at_frac); () = (link, at_frac)
    directions: tuple[float, ...] = (1.0,)  # +1 forward (toward +x), -1 backward
    # an impulse as a constant force over this pulse [s] (lab.core.disturbances.Impulse);
    # None: the instantaneous velocity jump of the lab's engine (MuJoCo: Contact.pulse_s)
    pulse_s: float | None = None

    def where(self) -> tuple[tuple[int, float], ...]:
        return self.points or ((self.link, self.at_frac),)


@dataclass(frozen=True)
class ImperfectionSpec:
    """One ``[[imperfection]]`` (after merging the study's ``[sensing]``,
    ``[actuation]`` and ``[plant]`` defaults and expanding its ``seeds``): the keyword
    arguments of :class:`lab.sim.imperfections.Sensing`, :class:`~lab.sim.imperfections.Actuation`
    and :func:`lab.sim.imperfections.perturbed`.  All three empty is the ideal case."""

    name: str
    sensing: Params = ()
    actuation: Params = ()
    plant: Params = ()
    seed: int | None = None


@dataclass(frozen=True)
class TimingSpec:
    """``[timing]``: the timing model of every trial (``latency`` of :func:`lab.simulate`:
    ``"ideal"``, ``"one_period"`` or seconds).  A study with a ``[timing]`` table also
    gets the real-time columns (``period_us``, ``solve_us_p99``, ``overruns``,
    ``realtime``).

    ``exclusive``: names of the study's controllers whose trials run with nothing else
    of the run beside them, so that their measured solve times are taken as on a robot,
    the controller alone on its processor (docs/realtime.md says what a busy machine
    does to them).  Only the schedule changes: not the cases, their keys or anything
    simulated."""

    latency: str | float = "ideal"
    exclusive: tuple[str, ...] = ()


@dataclass(frozen=True)
class SimulationSpec:
    """``[simulation]``: the arguments of :func:`lab.simulate`; ``engine`` names one of
    :data:`lab.sim.engines.ENGINES` (``"lab"``: the lab's own compiled RK4), and
    ``criterion`` (:data:`CRITERIA`) says which verdict judges a trial: ``"rule"``, the
    paper's failure criteria, or ``"physics"`` (the ``"mujoco"`` engine only)."""

    t_final_s: float = STANDARD_T_FINAL_S
    dt_s: float = 1e-4
    record_dt_s: float = 1e-3
    note: str = ""
    engine: str = "lab"
    criterion: str = "rule"


@dataclass(frozen=True)
class SearchSpec:
    """``[search]``: bisection for the largest survivable impulse, to ``resolution_Ns``,
    in ``[low_Ns, high_Ns]``, after ``probes`` evenly spaced coarse probes (which also
    check that survival is monotone in the impulse)."""

    low_Ns: float = 0.0
    high_Ns: float = 30.0
    resolution_Ns: float = 0.1
    probes: int = 7


@dataclass(frozen=True)
class BoundSpec:
    """``[bound]``: ask :func:`lab.recoverability_bound` for the physical limit."""

    enabled: bool = False
    params: Params = ()


@dataclass(frozen=True)
class OutputSpec:
    """``[output]``: what to keep and write."""

    trajectories: bool = False
    trajectory_dt_s: float = 0.01
    latex: bool = False
    plots: tuple[str, ...] = ()


@dataclass(frozen=True)
class Study:
    name: str
    title: str
    description: str
    path: str
    model: ModelSpec
    controllers: tuple[ControllerSpec, ...]
    disturbance: DisturbanceSpec
    simulation: SimulationSpec
    failure: Params
    search: SearchSpec | None = None
    bound: BoundSpec = field(default_factory=BoundSpec)
    output: OutputSpec = field(default_factory=OutputSpec)
    imperfections: tuple[ImperfectionSpec, ...] = ()  # () = the ideal case only
    plugins: tuple[str, ...] = ()  # imported before the study runs, in every worker
    timing: TimingSpec | None = None  # None: no [timing] table, the ideal timing
    # [contact]: the keywords of lab.core.contact.Contact, every default written out;
    # None for the lab's engine, whose foot is the paper's rule
    contact: Params | None = None
    # [[world]]: each controller runs in each (its variant names the world); () = the
    # one world of [simulation]
    worlds: tuple[WorldSpec, ...] = ()
    # ((name, variant), "continuous" | "sampled") of each controller, when the study was
    # loaded with runnable=True (its controllers built once); () otherwise
    controller_kinds: tuple = field(default=(), compare=False, repr=False)

    @property
    def kind(self) -> str:
        """``"search"`` (largest survivable impulse) or ``"grid"`` (one trial per case)."""
        return "search" if self.search is not None else "grid"

    def world(self, c: ControllerSpec) -> WorldSpec:
        """The engine and criterion controller entry ``c`` runs under."""
        return c.world or WorldSpec(self.simulation.engine, self.simulation.criterion)

    @property
    def engines(self) -> set[str]:
        """Every engine the study's trials run in."""
        return {w.engine for w in self.worlds} if self.worlds else {self.simulation.engine}

    @property
    def criteria(self) -> FailureCriteria:
        return FailureCriteria(**params_dict(self.failure))

    def as_dict(self) -> dict:
        """The resolved study (every default filled in), JSON-able."""

        def plain(obj):
            if isinstance(obj, dict):
                return {k: plain(v) for k, v in obj.items()}
            if isinstance(obj, (list, tuple)):
                return [plain(v) for v in obj]
            return obj

        d = asdict(self)
        for key in ("model", "bound"):
            d[key]["params"] = params_dict(getattr(self, key).params)
        d["controllers"] = [
            {**asdict(c), "params": params_dict(c.params)} for c in self.controllers
        ]
        d["failure"] = params_dict(self.failure)
        d["imperfections"] = [
            {
                "name": i.name,
                "sensing": params_dict(i.sensing),
                "actuation": params_dict(i.actuation),
                "plant": params_dict(i.plant),
                "seed": i.seed,
            }
            for i in self.imperfections
        ]
        d["kind"] = self.kind
        d.pop("controller_kinds")
        if self.contact is None:
            d.pop("contact")
        else:
            d["contact"] = params_dict(self.contact)
        if self.timing is None:  # the resolved config of a study without [timing] is unchanged
            d.pop("timing")
        return plain(d)
