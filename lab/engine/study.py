"""Declared studies: one TOML file each (``studies/<name>.toml``), loaded and validated
into frozen dataclasses.

Every key of a study file is known here; an unknown key or a bad value is a
``ValueError`` that names the file and the key.  Loading needs no CasADi: the
checks that need the controller registry (names, parameter names and values) are in
:func:`check_runnable`, which the runner calls before it starts.

The schema, every key with its default (docs/study-schema.md has the same table)::

    [study]       name (file stem), title (name), description (""), plugins ([]:
                  module names or .py paths relative to the study file)
    [model]       builder ("double_pendulum" | "planar_biped"), params ({}: the
                  builder's keywords, e.g. m1, m2, L1, L2, c1, c2, I1, I2)
    [simulation]  t_final_s (5.0; another value needs note), dt_s (1e-4),
                  record_dt_s (1e-3), note ("")
    [failure]     foot_m ([-0.1, 0.1]), cop_tol_m (1e-3), min_normal_N (0.0),
                  max_joint_rad (pi/2), torso_above_horizontal (true),
                  rest_angle_rad (0.05), rest_rate_rads (0.1), friction (absent: none)
    [disturbance] kind ("impulse" | "push"), link (-1), at_frac (0.5), t_s (0.0),
                  impulse_Ns (list or {start, stop, step}; not with [search]),
                  force_N, duration_s (push: lists or grids, every pair is a case)
    [search]      low_Ns (0.0), high_Ns (30.0), resolution_Ns (0.1), probes (7)
    [bound]       enabled (false), params ({}: keywords of lab.recoverability_bound)
    [timing]      latency ("ideal" | "one_period" | seconds), exclusive ([]:
                  controllers whose trials run first, one at a time, alone)
    [[controller]] name (required), variant ("default" or the params as k=v),
                  params ({}), paper (name, if data/paper.toml has it), sweep ({}:
                  lists of values, one variant per combination)
    [output]      trajectories (false), trajectory_dt_s (0.01), latex (false),
                  plots ([]: "bars", "response", "compare", "sweep")
"""

from __future__ import annotations

import itertools
import math
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from lab.core.failure import FailureCriteria
from lab.core.models import MODEL_PARAMS, model_params
from lab.core.paper import package_dir, paper_data

STUDY_DIR = package_dir("studies", "studies")  # studies/*.toml, in the source tree or installed

# The lab's standard trial length [s]: failure "not back at upright rest by t_final"
# depends on it, so a study that changes it must say why (``[simulation] note``).
STANDARD_T_FINAL_S = 5.0

MODEL_BUILDERS = tuple(MODEL_PARAMS)
DISTURBANCE_KINDS = ("impulse", "push")
PLOT_KINDS = ("bars", "response", "compare", "sweep", "push_map", "ranking", "animation")

Params = tuple[tuple[str, Any], ...]


def _freeze(value):
    """TOML value -> hashable: lists become tuples, tables become sorted pairs."""
    if isinstance(value, list):
        return tuple(_freeze(v) for v in value)
    if isinstance(value, dict):
        return tuple((k, _freeze(v)) for k, v in value.items())
    return value


def _thaw(value):
    """Params -> plain JSON-able values (tuples become lists)."""
    if isinstance(value, tuple):
        return [_thaw(v) for v in value]
    return value


def params_dict(params: Params) -> dict[str, Any]:
    """A Params tuple as a plain dict of JSON-able values (lists, numbers, strings)."""
    return {k: _thaw(v) for k, v in params}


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
    of the run beside them (:class:`lab.engine.runner._Driver`), so that their measured
    solve times are taken as on a robot, the controller alone on its processor.  On
    this 2-core machine a thread is stopped for up to ~4 ms when both cores are busy
    and not at all when one is idle (docs/realtime.md).  Only the schedule changes: not
    the cases, their keys or anything simulated."""

    latency: str | float = "ideal"
    exclusive: tuple[str, ...] = ()


@dataclass(frozen=True)
class SimulationSpec:
    """``[simulation]``: the arguments of :func:`lab.simulate`."""

    t_final_s: float = STANDARD_T_FINAL_S
    dt_s: float = 1e-4
    record_dt_s: float = 1e-3
    note: str = ""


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

    @property
    def kind(self) -> str:
        """``"search"`` (largest survivable impulse) or ``"grid"`` (one trial per case)."""
        return "search" if self.search is not None else "grid"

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
        if self.timing is None:  # the resolved config of a study without [timing] is unchanged
            d.pop("timing")
        return plain(d)


# --- validation helpers ------------------------------------------------------------


class _Errors:
    """Every mistake of one study file, collected so that one ``ValueError`` lists
    them all (one line each, each naming the file and the key)."""

    def __init__(self, file: str):
        self.file = file
        self.lines: list[str] = []
        self.failed: set[str] = set()  # sections with at least one mistake

    def add(self, message: str) -> None:
        line = " ".join(str(message).split())  # one line, whatever the message held
        if not line.startswith(self.file):
            line = f"{self.file}: {line}"
        if line not in self.lines:
            self.lines.append(line)

    def section(self, name: str, fn, *args, fallback=None):
        """``fn(*args)``, or ``fallback`` when it stops at a mistake; either way, every
        mistake it found is kept and the section is marked as failed."""
        n = len(self.lines)
        try:
            value = fn(*args)
        except ValueError as err:
            self.add(str(err))
            value = fallback
        if len(self.lines) > n:
            self.failed.add(name)
        return value

    def ok(self, *names: str) -> bool:
        return not self.failed & set(names)

    def raise_if_any(self) -> None:
        if len(self.lines) == 1:
            raise ValueError(self.lines[0])
        if self.lines:
            raise ValueError(
                f"{self.file}: {len(self.lines)} mistakes, one per line:\n" + "\n".join(self.lines)
            )


class _Table:
    """Reads one TOML table, remembering which keys were used, for error messages.

    A bad value is recorded in ``errors`` (when given) and the default is used, so
    that the rest of the file is still checked; without ``errors`` it is raised."""

    def __init__(self, data: Any, where: str, file: str, errors: _Errors | None = None):
        if not isinstance(data, dict):
            raise ValueError(
                f"{file}: {where.strip() or 'the study'} must be a table, got {data!r}"
            )
        self.data, self.where, self.file = data, where, file
        self.errors = errors
        self.used: set[str] = set()

    def err(self, key: str, msg: str) -> ValueError:
        return ValueError(f"{self.file}: {self.where}{key} {msg}")

    def bad(self, key: str, msg: str) -> None:
        """Record a mistake at ``key`` (raise it when no error list is kept)."""
        if self.errors is None:
            raise self.err(key, msg)
        self.errors.add(str(self.err(key, msg)))

    def _key(self, key):
        return f"{self.where}{key}"

    def get(self, key, default=None, kind=None):
        self.used.add(key)
        if key not in self.data:
            return default
        v = self.data[key]
        if kind is not None and not _is(v, kind):
            self.bad(key, f"= {v!r} is not allowed: it must be {_kind_name(kind)}")
            return default
        return v

    def number(self, key, default, *, positive=False, nonneg=False, integer=False):
        v = self.get(key, default, int if integer else float)
        if v is None:
            return None
        v = int(v) if integer else float(v)
        if not math.isfinite(v):
            self.bad(key, f"= {v!r} is not allowed: it must be finite")
        elif positive and not v > 0:
            self.bad(key, f"= {v!r} is not allowed: it must be > 0")
        elif nonneg and not v >= 0:
            self.bad(key, f"= {v!r} is not allowed: it must be >= 0")
        else:
            return v
        return default

    def choice(self, key, default, choices):
        v = self.get(key, default, str)
        if v not in choices:
            self.bad(key, f"= {v!r} is not allowed: choose one of {', '.join(choices)}")
            return default
        return v

    def finish(self) -> None:
        unknown = [k for k in self.data if k not in self.used]
        if unknown:
            allowed = ", ".join(sorted(self.used))
            message = (
                f"{self.file}: unknown key {self._key(unknown[0])}"
                + (f" (and {', '.join(unknown[1:])})" if unknown[1:] else "")
                + f"; allowed in {self.where.rstrip('.').strip() or 'the top level'}: {allowed}"
            )
            if self.errors is None:
                raise ValueError(message)
            self.errors.add(message)

    def table(self, key: str, where: str) -> _Table:
        """The sub-table ``key`` (``{}`` when absent) as a ``_Table`` sharing the errors."""
        return _Table(self.get(key, {}), where, self.file, self.errors)


def _is(v, kind) -> bool:
    if kind is float:
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if kind is int:
        return isinstance(v, int) and not isinstance(v, bool)
    return isinstance(v, kind)


def _kind_name(kind) -> str:
    return {
        float: "a number",
        int: "an integer",
        str: "a string",
        bool: "true or false",
        list: "a list",
        dict: "a table",
    }.get(kind, getattr(kind, "__name__", str(kind)))


# A grid longer than this is a mistake (a step too small), not a study: each point
# is a simulated trial per controller, and 100,000 of them is about a day of work.
MAX_GRID_POINTS = 100_000


def magnitudes(t: _Table, key: str) -> tuple[float, ...]:
    """A list of numbers, or ``{start, stop, step}`` with ``stop`` included."""
    v = t.get(key, [])
    if isinstance(v, dict):
        g = _Table(v, f"{t.where}{key}.", t.file)
        start = g.number("start", None)
        stop = g.number("stop", None)
        step = g.number("step", None, positive=True)
        g.finish()
        if start is None or stop is None or step is None:
            raise t.err(key, "must give start, stop and step")
        n = round((stop - start) / step)
        if n < 0 or abs(start + n * step - stop) > 1e-9 * max(1.0, abs(stop)):
            raise t.err(
                key,
                f"= {v!r} is not allowed: (stop - start) must be a whole number >= 0 of steps",
            )
        if n + 1 > MAX_GRID_POINTS:
            raise t.err(key, f"= {v!r} is not allowed: {n + 1} points, at most {MAX_GRID_POINTS}")
        return tuple(round(start + i * step, 12) for i in range(n + 1))
    if not isinstance(v, list) or not all(_is(x, float) for x in v):
        raise t.err(key, f"= {v!r} is not allowed: give a list of numbers or {{start, stop, step}}")
    if len(v) > MAX_GRID_POINTS:
        raise t.err(key, f"has {len(v)} values, which is not allowed: at most {MAX_GRID_POINTS}")
    out = tuple(float(x) for x in v)
    if not all(math.isfinite(x) for x in out):
        raise t.err(key, f"= {v!r} is not allowed: every value must be finite")
    return out


def _params(t: _Table, key: str) -> Params:
    v = t.get(key, {})
    if not isinstance(v, dict):
        t.bad(key, f"= {v!r} is not allowed: it must be a table of parameters")
        return ()
    return _freeze(v)


# --- loading -----------------------------------------------------------------------


def study_path(name_or_path: str | Path) -> Path:
    """A study name (``paper-fig6``) or a path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.exists():
            raise ValueError(f"study file {str(p)!r} does not exist")
        return p
    cand = STUDY_DIR / f"{name_or_path}.toml"
    if not cand.exists():
        raise ValueError(
            f"study {str(name_or_path)!r} is not defined; available: {', '.join(available())}"
        )
    return cand


def available() -> list[str]:
    """Names of the shipped studies (``studies/*.toml``), sorted."""
    return sorted(p.stem for p in STUDY_DIR.glob("*.toml"))


def load(name_or_path: str | Path) -> Study:
    """Load and validate a study file."""
    path = study_path(name_or_path)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML: {err}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: cannot be read: {err}") from None
    return from_dict(data, file=str(path), default_name=path.stem)


def from_dict(data: dict, file: str = "<dict>", default_name: str = "study") -> Study:
    """Validate a study given as a dict (the parsed TOML).

    Every section is checked even after a mistake in another; the ``ValueError`` lists
    every mistake found, one line each.  A check across sections (e.g. ``[search]``
    with ``[disturbance]``) runs only when the sections it reads had no mistakes, so
    that a mistake is not reported twice.  A new section is one function and one line
    here."""
    errors = _Errors(file)
    top = _Table(data, "", file, errors)
    sec = errors.section
    name, title, description, plugins = sec(
        "study", _study_header, top, default_name, fallback=(default_name, default_name, "", ())
    )
    model = sec("model", _model, top, fallback=ModelSpec())
    sim = sec("simulation", _simulation, top, fallback=SimulationSpec())
    failure = sec("failure", _failure, top, fallback=_freeze(FailureCriteria().as_dict()))
    dist = sec("disturbance", _disturbance, top, fallback=DisturbanceSpec())
    search = sec("search", _search, top)
    if errors.ok("disturbance", "search"):
        sec("disturbance", _check_search_and_disturbance, search, dist, file)
    bound = sec("bound", _bound, top, fallback=BoundSpec())
    output = sec("output", _output, top, fallback=OutputSpec())
    controllers = sec("controller", _controller_list, top, model, fallback=())
    imperfections = sec("imperfection", _imperfections, top, model, file, fallback=())
    timing = sec("timing", _timing, top, file, controllers)
    top.finish()
    errors.raise_if_any()
    return Study(
        name=name,
        title=title,
        description=description,
        path=file,
        model=model,
        controllers=controllers,
        disturbance=dist,
        simulation=sim,
        failure=failure,
        search=search,
        bound=bound,
        output=output,
        imperfections=imperfections,
        plugins=plugins,
        timing=timing,
    )


def _plugins(s: _Table, file: str) -> tuple[str, ...]:
    """``[study] plugins``: module names, or ``.py`` paths relative to the study file
    (made absolute here, so that every worker finds them)."""
    from lab.core.plugins import resolve_plugin

    v = s.get("plugins", [], list)
    if not all(isinstance(x, str) and x.strip() for x in v):
        s.bad("plugins", f"= {v!r} is not allowed: it must be a list of module names or .py paths")
        return ()
    base = Path(file).parent if Path(file).is_file() else Path.cwd()
    try:
        return tuple(resolve_plugin(x, base) for x in v)
    except ValueError as err:
        s.bad("plugins", f"= {v!r} is not allowed: {err}")
        return ()


def _timing(top: _Table, file: str, controllers) -> TimingSpec | None:
    """``[timing] latency = "ideal" | "one_period" | seconds``, ``exclusive = [names]``."""
    from lab.sim.imperfections import check_latency

    if "timing" not in top.data:
        return None
    t = _Table(top.get("timing", {}, dict), "[timing] ", file)
    value = t.get("latency", "ideal")
    try:
        latency = check_latency(value)
    except ValueError as err:
        raise ValueError(f"{file}: [timing] {err}") from None
    names = sorted({c.name for c in controllers or ()})
    exclusive = t.get("exclusive", [], list)
    for name in exclusive:
        if name not in names:
            t.bad(
                "exclusive",
                f"= {exclusive!r} is not allowed: {name!r} is not a controller of this study "
                f"(its controllers: {', '.join(names) or 'none'})",
            )
    t.finish()
    return TimingSpec(latency=latency, exclusive=tuple(dict.fromkeys(exclusive)))


def _study_header(top: _Table, default_name: str) -> tuple[str, str, str, tuple[str, ...]]:
    """``[study]``: name, title, description, plugins."""
    s = top.table("study", "[study] ")
    name = s.get("name", default_name, str)
    title = s.get("title", name, str)
    description = s.get("description", "", str)
    plugins = _plugins(s, s.file)
    s.finish()
    return name, title, description, plugins


def _model(top: _Table) -> ModelSpec:
    """``[model]``: the builder and its parameters, checked by building the parameters."""
    m = top.table("model", "[model] ")
    model = ModelSpec(m.choice("builder", "double_pendulum", MODEL_BUILDERS), _params(m, "params"))
    m.finish()
    _check_model(model, top.file)
    return model


def _simulation(top: _Table) -> SimulationSpec:
    """``[simulation]``: the trial length (a whole number of steps; another than the
    lab's standard needs a note), the step and the recording step."""
    file = top.file
    t = top.table("simulation", "[simulation] ")
    sim = SimulationSpec(
        t_final_s=t.number("t_final_s", STANDARD_T_FINAL_S, positive=True),
        dt_s=t.number("dt_s", 1e-4, positive=True),
        record_dt_s=t.number("record_dt_s", 1e-3, positive=True),
        note=t.get("note", "", str),
    )
    t.finish()
    n_steps = round(sim.t_final_s / sim.dt_s)
    if abs(n_steps * sim.dt_s - sim.t_final_s) > 1e-9 * max(1.0, sim.t_final_s):
        t.bad(
            "t_final_s",
            f"= {sim.t_final_s!r} is not allowed with dt_s = {sim.dt_s!r}: it must be a "
            "whole number of steps",
        )
    if sim.t_final_s != STANDARD_T_FINAL_S and not sim.note.strip():
        raise ValueError(
            f"{file}: [simulation] t_final_s = {sim.t_final_s!r} differs from the lab's "
            f"{STANDARD_T_FINAL_S} s, which changes what counts as a failure (the trial "
            "must be back at rest by t_final): say why in [simulation] note"
        )
    return sim


def _disturbance(top: _Table) -> DisturbanceSpec:
    """``[disturbance]``: kind, where it acts, and the magnitudes."""
    d = top.table("disturbance", "[disturbance] ")
    kind = d.choice("kind", "impulse", DISTURBANCE_KINDS)
    link = d.get("link", -1, int)
    at = d.number("at_frac", 0.5)
    if not 0.0 <= at <= 1.0:
        d.bad("at_frac", f"= {at!r} is not allowed: it must lie in [0, 1]")
    t_s = d.number("t_s", 0.0, nonneg=True)
    points = []
    for pt in d.get("points", [], list):
        if (
            not (isinstance(pt, list) and len(pt) == 2 and _is(pt[0], int) and _is(pt[1], float))
            or not 0.0 <= pt[1] <= 1.0
        ):
            d.bad("points", f"= {pt!r} is not allowed: each point is [link, at_frac]")
            continue
        points.append((int(pt[0]), float(pt[1])))
    directions = d.get("directions", [1.0], list)
    if not directions or any(not _is(x, float) or x not in (1, -1) for x in directions):
        d.bad("directions", f"= {directions!r} is not allowed: a list of 1 and -1")
        directions = [1.0]

    def grid(key):
        try:
            return magnitudes(d, key)
        except ValueError as err:
            d.errors.add(str(err))
            return ()

    dist = DisturbanceSpec(
        kind=kind,
        link=link,
        at_frac=at,
        t_s=t_s,
        impulse_Ns=grid("impulse_Ns") if kind == "impulse" else (),
        force_N=grid("force_N") if kind == "push" else (),
        duration_s=grid("duration_s") if kind == "push" else (),
        points=tuple(points),
        directions=tuple(float(x) for x in directions),
    )
    if any(x <= 0 for x in dist.duration_s):
        d.bad("duration_s", f"= {list(dist.duration_s)!r} is not allowed: each must be > 0")
    d.finish()
    return dist


def _search(top: _Table) -> SearchSpec | None:
    """``[search]`` (None when absent): the bracket, the resolution and the probes."""
    if "search" not in top.data:
        return None
    q = top.table("search", "[search] ")
    search = SearchSpec(
        low_Ns=q.number("low_Ns", 0.0, nonneg=True),
        high_Ns=q.number("high_Ns", 30.0, positive=True),
        resolution_Ns=q.number("resolution_Ns", 0.1, positive=True),
        probes=q.number("probes", 7, integer=True),
    )
    q.finish()
    _check_search(search, top.file)
    return search


def _check_search_and_disturbance(
    search: SearchSpec | None, dist: DisturbanceSpec, file: str
) -> None:
    if search is not None:
        if dist.kind != "impulse":
            raise ValueError(
                f"{file}: [search] needs [disturbance] kind = 'impulse' (it searches the "
                "impulse magnitude); use a force x duration grid for pushes"
            )
        if dist.impulse_Ns:
            raise ValueError(
                f"{file}: [disturbance] impulse_Ns is not allowed with [search]: the search "
                "chooses the magnitudes"
            )
        if dist.points or dist.directions != (1.0,):
            raise ValueError(
                f"{file}: [disturbance] points and directions need a grid study (no [search])"
            )
    elif dist.kind == "impulse" and not dist.impulse_Ns:
        raise ValueError(
            f"{file}: [disturbance] impulse_Ns is missing: give the magnitudes, or add [search]"
        )
    elif dist.kind == "push" and not (dist.force_N and dist.duration_s):
        raise ValueError(f"{file}: [disturbance] a push needs force_N and duration_s")


def _bound(top: _Table) -> BoundSpec:
    """``[bound]``: whether to compute the physical limit, and its keywords."""
    b = top.table("bound", "[bound] ")
    bound = BoundSpec(enabled=b.get("enabled", False, bool), params=_params(b, "params"))
    b.finish()
    return bound


def _output(top: _Table) -> OutputSpec:
    """``[output]``: trajectories, LaTeX, plots (each plot needs its kind of study)."""
    has_search = "search" in top.data  # declared, even if it has a mistake of its own
    o = top.table("output", "[output] ")
    plots = o.get("plots", [], list)
    if not all(isinstance(p, str) and p in PLOT_KINDS for p in plots):
        o.bad("plots", f"= {plots!r} is not allowed: each of {', '.join(PLOT_KINDS)}")
        plots = [p for p in plots if isinstance(p, str) and p in PLOT_KINDS]
    output = OutputSpec(
        trajectories=o.get("trajectories", False, bool),
        trajectory_dt_s=o.number("trajectory_dt_s", 0.01, positive=True),
        latex=o.get("latex", False, bool),
        plots=tuple(plots),
    )
    o.finish()
    if "bars" in output.plots and not has_search:
        o.bad("plots", "'bars' (the Fig. 6 look-alike) needs a [search] study")
    if "animation" in output.plots and has_search:
        o.bad("plots", "'animation' needs a grid study (fixed pushes, no [search])")
    for p in ("response", "compare"):
        if p in output.plots and not output.trajectories:
            o.bad("plots", f"{p!r} needs [output] trajectories = true")
    return output


def _controller_list(top: _Table, model: ModelSpec) -> tuple[ControllerSpec, ...]:
    """``[[controller]]`` entries, each expanded over its sweep; (name, variant) unique."""
    file = top.file
    ctrl_list = top.get("controller", [])
    if not isinstance(ctrl_list, list) or not ctrl_list:
        raise ValueError(f"{file}: [[controller]] is missing: a study needs at least one")
    paper = paper_data()
    out = []
    for i, entry in enumerate(ctrl_list):
        try:
            out.extend(_controllers(entry, i, file, paper, _is_fig4(model)))
        except ValueError as err:
            top.errors.add(str(err))
    seen = set()
    for c in out:
        if (c.name, c.variant) in seen:
            top.errors.add(
                f"{file}: [[controller]] {c.name!r} variant {c.variant!r} appears twice; "
                "give each entry a distinct variant"
            )
        seen.add((c.name, c.variant))
    return tuple(out)


PLANT_KEYS = ("mass", "length", "com")


def _imperfections(top: _Table, model: ModelSpec, file: str) -> tuple[ImperfectionSpec, ...]:
    """``[sensing]``, ``[actuation]``, ``[plant]`` (defaults for every entry) and
    ``[[imperfection]]`` entries: ``name``, the same three tables, and ``seeds`` (one
    case per seed: it seeds the sensing noise and the plant's random draws)."""
    from lab.sim.imperfections import Actuation, Sensing, perturbed

    base = {k: top.get(k, {}, dict) for k in ("sensing", "actuation", "plant")}
    entries = top.get("imperfection", [], list)
    if not entries and not any(base.values()):
        return ()
    if not entries:
        entries = [{"name": "imperfect"}]
    nominal = model_params(model.builder, params_dict(model.params))
    out = []
    for i, entry in enumerate(entries):
        t = _Table(entry, f"[[imperfection]] #{i + 1} ", file)
        name = t.get("name", None, str)
        if not name:
            raise t.err("name", "is missing: every imperfection needs a name")
        parts = {k: {**base[k], **t.get(k, {}, dict)} for k in base}
        seeds = t.get("seeds", [None], list)
        t.finish()
        for seed in seeds:
            if seed is not None and not (_is(seed, int) and seed >= 0):
                raise t.err("seeds", f"= {seeds!r} is not allowed: integers >= 0")
            sens, act, plant = (dict(parts[k]) for k in ("sensing", "actuation", "plant"))
            if seed is not None:
                if sens:
                    sens["seed"] = seed
                if plant:
                    plant["seed"] = seed
            unknown = sorted(set(plant) - set(PLANT_KEYS) - {"seed"})
            if unknown:
                raise t.err("plant", f"has unknown key(s) {unknown}; allowed: {PLANT_KEYS}")
            try:
                Sensing(**sens)
                Actuation(**act)
                perturbed(nominal, **plant)
            except (TypeError, ValueError) as err:
                raise t.err(f"{name!r}", f"is not allowed: {err}") from None
            out.append(
                ImperfectionSpec(
                    name, _freeze_items(sens), _freeze_items(act), _freeze_items(plant), seed
                )
            )
    names = [(imp.name, imp.seed) for imp in out]
    if len(set(names)) != len(names):
        raise ValueError(f"{file}: [[imperfection]] names repeat: {[n for n, _ in names]}")
    return tuple(out)


def _freeze_items(d: dict) -> Params:
    return tuple((k, _freeze(v)) for k, v in sorted(d.items()))


def _check_model(model: ModelSpec, file: str) -> None:

    try:
        model_params(model.builder, params_dict(model.params))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{file}: [model] params: {err}") from None


def _check_search(s: SearchSpec, file: str) -> None:
    r = s.resolution_Ns
    for key in ("low_Ns", "high_Ns"):
        v = getattr(s, key)
        if abs(round(v / r) * r - v) > 1e-9 * max(1.0, v):
            raise ValueError(
                f"{file}: [search] {key} = {v!r} is not allowed: it must be a whole multiple "
                f"of resolution_Ns = {r!r}"
            )
    if not s.high_Ns > s.low_Ns:
        raise ValueError(f"{file}: [search] high_Ns = {s.high_Ns!r} must exceed low_Ns")
    n_steps = round((s.high_Ns - s.low_Ns) / r)
    if not 2 <= s.probes <= n_steps + 1:
        raise ValueError(
            f"{file}: [search] probes = {s.probes!r} is not allowed: it must lie in "
            f"[2, {n_steps + 1}] (the bracket holds {n_steps + 1} grid points)"
        )


def _failure(top: _Table) -> Params:
    """``[failure]``: the keywords of :class:`FailureCriteria`, checked by building it."""
    t = top.table("failure", "[failure] ")
    defaults = FailureCriteria().as_dict()
    values = {}
    for key, default in defaults.items():
        v = t.get(key, default)
        if key == "foot_m":
            if not (isinstance(v, (list, tuple)) and len(v) == 2 and all(_is(x, float) for x in v)):
                t.bad(key, f"= {v!r} is not allowed: it must be [lo, hi] in metres")
                v = default
            v = [float(x) for x in v]
        elif key == "torso_above_horizontal":
            if not isinstance(v, bool):
                t.bad(key, f"= {v!r} is not allowed: it must be true or false")
                v = default
        elif key == "friction" and (v is None or v == "none"):
            v = None
        elif not _is(v, float):
            t.bad(key, f"= {v!r} is not allowed: it must be a number")
            v = default
        else:
            v = float(v)
        values[key] = v
    t.finish()
    try:
        FailureCriteria(**{k: tuple(v) if k == "foot_m" else v for k, v in values.items()})
    except (TypeError, ValueError) as err:
        raise ValueError(f"{top.file}: [failure] {err}") from None
    return _freeze(values)


def _is_fig4(model: ModelSpec) -> bool:
    """Is this the Fig. 4 model, the one the paper's published impulses are for?"""
    p = params_dict(model.params)
    fig4 = {"m1": 35.0, "m2": 35.0, "L1": 1.0, "L2": 1.0}
    return model.builder == "double_pendulum" and all(p.get(k, v) == v for k, v in fig4.items())


def _controllers(entry, i: int, file: str, paper: dict, fig4: bool = True) -> list[ControllerSpec]:
    t = _Table(entry, f"[[controller]] #{i + 1} ", file)
    name = t.get("name", None, str)
    if not name:
        raise t.err("name", "is missing: name a registered controller")
    t.where = f"[[controller]] {name!r} "
    variant = t.get("variant", None, str)
    params = _params(t, "params")
    paper_key = t.get("paper", None, str)
    sweep = t.get("sweep", {}, dict)
    t.finish()
    if paper_key is not None and paper_key not in paper.get("max_impulse", {}):
        raise t.err(
            "paper",
            f"= {paper_key!r} is not allowed: data/paper.toml has "
            f"{', '.join(paper.get('max_impulse', {}))}",
        )
    # the paper's numbers are for the Fig. 4 model: attach them by default only there
    if paper_key is None and fig4 and name in paper.get("max_impulse", {}):
        paper_key = name
    for k, values in sweep.items():
        if not isinstance(values, list) or not values:
            raise t.err(f"sweep.{k}", f"= {values!r} is not allowed: give a non-empty list")
        if k in dict(params):
            raise t.err(f"sweep.{k}", "is also in params: give it in one place")
    if math.prod(len(v) for v in sweep.values()) > MAX_GRID_POINTS:
        raise t.err("sweep", f"has more than {MAX_GRID_POINTS} combinations, which is not allowed")
    base = variant or ("default" if not params else _label(params))
    if not sweep:
        return [ControllerSpec(name, base, params, paper_key)]
    out = []
    for combo in itertools.product(*sweep.values()):
        extra = tuple(zip(sweep.keys(), (_freeze(v) for v in combo)))
        label = _label(extra)
        out.append(
            ControllerSpec(
                name,
                label if base == "default" else f"{base},{label}",
                params + extra,
                paper_key,
            )
        )
    return out


def _label(params: Params) -> str:
    return ",".join(f"{k}={_thaw(v)}" for k, v in params)


# --- checks that need the controller registry ---------------------------------------


def check_runnable(study: Study) -> dict[tuple[str, str], str]:
    """Controllers registered, their parameter names known and their values accepted
    (each is built once on the study's model), else a ``ValueError`` naming the
    missing controller or the bad key and the file.  Returns each (name, variant)'s
    kind, ``"continuous"`` or ``"sampled"``."""
    import controllers

    controllers.load_plugins(study.plugins)
    missing = sorted({c.name for c in study.controllers} - set(controllers.available()))
    if missing:
        raise ValueError(
            f"study {study.name!r} ({study.path}) needs controller(s) {', '.join(missing)}, "
            f"which {'is' if len(missing) == 1 else 'are'} not registered; "
            f"available: {', '.join(controllers.available())}"
        )
    from lab.core.models import build_model

    model = build_model(_model_params(study.model))
    errors = _Errors(study.path)
    kinds = {}
    for c in study.controllers:
        allowed = controllers.parameters(c.name)
        unknown = [k for k, _ in c.params if k not in allowed]
        if unknown:
            errors.add(
                f"{study.path}: [[controller]] {c.name!r} params.{unknown[0]} is not a "
                f"parameter of {c.name!r}; allowed: {', '.join(allowed)}"
            )
            continue
        try:
            ctrl = controllers.make(c.name, model, **resolved_controller_params(study, c))
        except (TypeError, ValueError) as err:
            errors.add(
                f"{study.path}: [[controller]] {c.name!r} variant {c.variant!r} params: {err}"
            )
            continue
        kinds[(c.name, c.variant)] = getattr(ctrl, "kind", "continuous")
    errors.raise_if_any()
    return kinds


def _model_params(spec: ModelSpec):

    return model_params(spec.builder, params_dict(spec.params))


def resolved_controller_params(study: Study, c: ControllerSpec) -> dict:
    """The controller's parameters as built, every default written out (so that two
    descriptions of the same controller are one case, and a case records what ran).

    The study's foot (``[failure] foot_m``) is passed to every controller that takes
    ``foot_m`` and does not set it, so a controller and the failure check always agree
    on the foot."""
    import controllers

    given = params_dict(c.params)
    params = {}
    for k, default in controllers.parameters(c.name).items():
        plain = _json_plain(default)
        if plain is not _NOT_JSON:
            params[k] = plain
    for k, v in given.items():
        # 1 and 1.0 are one gain: an integer where the default is a float becomes a float.
        if isinstance(params.get(k), float) and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        params[k] = v
    if "foot_m" in controllers.parameters(c.name) and "foot_m" not in given:
        params["foot_m"] = list(params_dict(study.failure)["foot_m"])
    return params


_NOT_JSON = object()


def _json_plain(value):
    """``value`` as JSON-able data (tuples become lists), or ``_NOT_JSON``."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)):
        out = [_json_plain(v) for v in value]
        return _NOT_JSON if any(v is _NOT_JSON for v in out) else out
    return _NOT_JSON
