"""The section readers of a study file: one function per TOML table.

Each reader takes the file's top :class:`~lab.engine.checks.Table` and returns its
section's dataclass (:mod:`lab.engine.spec`), recording every mistake it finds;
:func:`lab.engine.study.from_dict` calls them in order.  A new section is one reader
here and one line there.
"""

from __future__ import annotations

from pathlib import Path

from lab.core.failure import FailureCriteria
from lab.core.models import model_params
from lab.engine.checks import Table, is_kind, magnitudes, table_params
from lab.engine.spec import (
    CRITERIA,
    DISTURBANCE_KINDS,
    MODEL_BUILDERS,
    PLOT_KINDS,
    STANDARD_T_FINAL_S,
    BoundSpec,
    DisturbanceSpec,
    ImperfectionSpec,
    ModelSpec,
    OutputSpec,
    Params,
    SearchSpec,
    SimulationSpec,
    TimingSpec,
    WorldSpec,
    freeze,
    params_dict,
)


def read_plugins(s: Table, file: str) -> tuple[str, ...]:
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


def read_timing(top: Table, controllers) -> TimingSpec | None:
    """``[timing] latency = "ideal" | "one_period" | seconds``, ``exclusive = [names]``."""
    from lab.sim.imperfections import check_latency

    if "timing" not in top.data:
        top.get("timing")  # an allowed key, though absent
        return None
    t = top.table("timing", "[timing] ")
    value = t.get("latency", "ideal")
    try:
        latency = check_latency(value)
    except ValueError as err:
        t.bad("latency", str(err).removeprefix("latency "))
        latency = "ideal"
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
    exclusive = tuple(dict.fromkeys(n for n in exclusive if n in names))
    return TimingSpec(latency=latency, exclusive=exclusive)


def read_study_header(top: Table, default_name: str) -> tuple[str, str, str, tuple[str, ...]]:
    """``[study]``: name, title, description, plugins."""
    s = top.table("study", "[study] ")
    name = s.get("name", default_name, str)
    title = s.get("title", name, str)
    description = s.get("description", "", str)
    plugins = read_plugins(s, s.file)
    s.finish()
    return name, title, description, plugins


def read_model(top: Table) -> ModelSpec:
    """``[model]``: the builder and its parameters, checked by building the parameters."""
    m = top.table("model", "[model] ")
    model = ModelSpec(
        m.choice("builder", "double_pendulum", MODEL_BUILDERS), table_params(m, "params")
    )
    m.finish()
    _check_model(model, top.file)
    return model


def read_simulation(top: Table) -> SimulationSpec:
    """``[simulation]``: the trial length (a whole number of steps; another than the
    lab's standard needs a note), the step, the recording step, the engine and the
    criterion (``"physics"`` needs an engine with a foot body, ``"mujoco"``)."""
    t = top.table("simulation", "[simulation] ")
    sim = SimulationSpec(
        t_final_s=t.number("t_final_s", STANDARD_T_FINAL_S, positive=True),
        dt_s=t.number("dt_s", 1e-4, positive=True),
        record_dt_s=t.number("record_dt_s", 1e-3, positive=True),
        note=t.get("note", "", str),
        engine=_engine(t),
        criterion=t.choice("criterion", "rule", CRITERIA),
    )
    t.finish()
    if sim.criterion == "physics" and sim.engine != "mujoco":
        t.bad(
            "criterion",
            f"= 'physics' is not allowed with engine = {sim.engine!r}: the physics verdict "
            "needs engine = 'mujoco' (a foot that can roll and slide); use criterion = 'rule'",
        )
    n_steps = round(sim.t_final_s / sim.dt_s)
    if abs(n_steps * sim.dt_s - sim.t_final_s) > 1e-9 * max(1.0, sim.t_final_s):
        t.bad(
            "t_final_s",
            f"= {sim.t_final_s!r} is not allowed with dt_s = {sim.dt_s!r}: it must be a "
            "whole number of steps",
        )
    if sim.t_final_s != STANDARD_T_FINAL_S and not sim.note.strip():
        t.bad(
            "t_final_s",
            f"= {sim.t_final_s!r} differs from the lab's {STANDARD_T_FINAL_S} s, which "
            "changes what counts as a failure (the trial must be back at rest by t_final): "
            "say why in [simulation] note",
        )
    return sim


def _engine(t: Table) -> str:
    """``[simulation] engine``: a name of :data:`lab.sim.engines.ENGINES` (``"lab"``)."""
    from lab.sim.engines import check_engine

    value = t.get("engine", "lab")
    try:
        return check_engine(value)
    except ValueError as err:
        t.bad("engine", str(err).removeprefix("engine "))
        return "lab"


def read_worlds(top: Table, sim: SimulationSpec) -> tuple[WorldSpec, ...]:
    """``[[world]]`` (optional): the engines and criteria every controller runs under,
    each entry an ``engine`` and a ``criterion`` as in ``[simulation]``; () when absent."""
    entries = top.get("world", [], list)
    worlds = []
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict):
            top.bad("world", f"= {entry!r} is not allowed: each [[world]] is a table")
            continue
        t = Table(entry, f"[[world]] #{i + 1} ", top.file, top.errors)
        w = WorldSpec(_engine(t), t.choice("criterion", "rule", CRITERIA))
        t.finish()
        if w.criterion == "physics" and w.engine != "mujoco":
            t.bad("criterion", f"= 'physics' is not allowed with engine = {w.engine!r}: the "
                  "physics verdict needs engine = 'mujoco'")  # fmt: skip
        if w in worlds:
            t.bad("engine", f"= {w.engine!r} with criterion = {w.criterion!r} is declared twice")
        worlds.append(w)
    if worlds and ("engine" in sim_keys(top) or "criterion" in sim_keys(top)):
        top.bad("world", "is not allowed beside [simulation] engine or criterion: say the "
                "engine and criterion of each world in its [[world]] entry")  # fmt: skip
    return tuple(worlds)


def sim_keys(top: Table) -> set:
    sim = top.data.get("simulation", {})
    return set(sim) if isinstance(sim, dict) else set()


def read_contact(
    top: Table, sim: SimulationSpec, sim_ok: bool = True, worlds: tuple = ()
) -> Params | None:
    """``[contact]``: the keywords of :class:`lab.core.contact.Contact`, each checked by
    it (every default written out); None when every trial runs in the lab's engine,
    which has no foot body (a ``[contact]`` there is a mistake: it would be silently
    ignored)."""
    from lab.core.contact import Contact

    lab_only = {w.engine for w in worlds} <= {"lab"} if worlds else sim.engine == "lab"
    if "contact" not in top.data:
        top.get("contact")  # an allowed key, though absent
        return None if lab_only else freeze(Contact().as_dict())
    t = top.table("contact", "[contact] ")
    values = {}
    for key, default in Contact().as_dict().items():
        v = t.get(key, default, float)
        try:
            Contact(**{key: v})  # one field at a time, so that every bad one is named
        except ValueError as err:
            t.bad(key, str(err).removeprefix(f"{key} "))
            v = default
        values[key] = float(v)
    t.finish()
    if sim_ok and lab_only:
        raise ValueError(
            f"{top.file}: [contact] is not allowed with [simulation] engine = 'lab': the "
            "lab's engine pins the ankle and judges the foot by the paper's CoP rule; "
            "choose another engine or remove [contact]"
        )
    contact = Contact(**values)
    if sim_ok:
        try:
            contact.check_step(sim.dt_s)
        except ValueError as err:
            t.bad("timeconst_s", str(err).removeprefix("timeconst_s "))
    return freeze(contact.as_dict())


def read_disturbance(top: Table) -> DisturbanceSpec:
    """``[disturbance]``: kind, where it acts, and the magnitudes."""
    d = top.table("disturbance", "[disturbance] ")
    kind = d.choice("kind", "impulse", DISTURBANCE_KINDS)
    link = d.get("link", -1, int)
    at = d.number("at_frac", 0.5)
    if not 0.0 <= at <= 1.0:
        d.bad("at_frac", f"= {at!r} is not allowed: it must lie in [0, 1]")
    t_s = d.number("t_s", 0.0, nonneg=True)
    pulse = d.get("pulse_s", None)
    if pulse is not None and (not is_kind(pulse, float) or not 0.0 < pulse <= 1.0):
        d.bad("pulse_s", f"= {pulse!r} is not allowed: a number of seconds in (0, 1]")
        pulse = None
    if pulse is not None and kind != "impulse":
        d.bad("pulse_s", "is not allowed with kind = 'push': a push has its duration_s")
        pulse = None
    points = []
    for pt in d.get("points", [], list):
        if (
            not (
                isinstance(pt, list)
                and len(pt) == 2
                and is_kind(pt[0], int)
                and is_kind(pt[1], float)
            )
            or not 0.0 <= pt[1] <= 1.0
        ):
            d.bad("points", f"= {pt!r} is not allowed: each point is [link, at_frac]")
            continue
        points.append((int(pt[0]), float(pt[1])))
    directions = d.get("directions", [1.0], list)
    if not directions or any(not is_kind(x, float) or x not in (1, -1) for x in directions):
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
        pulse_s=None if pulse is None else float(pulse),
    )
    if any(x <= 0 for x in dist.duration_s):
        d.bad("duration_s", f"= {list(dist.duration_s)!r} is not allowed: each must be > 0")
    d.finish()
    return dist


def read_search(top: Table) -> SearchSpec | None:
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


def check_search_and_disturbance(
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


def read_bound(top: Table) -> BoundSpec:
    """``[bound]``: whether to compute the physical limit, and its keywords."""
    b = top.table("bound", "[bound] ")
    bound = BoundSpec(enabled=b.get("enabled", False, bool), params=table_params(b, "params"))
    b.finish()
    return bound


def read_output(top: Table) -> OutputSpec:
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


PLANT_KEYS = ("mass", "length", "com")


def read_imperfections(top: Table, model: ModelSpec, file: str) -> tuple[ImperfectionSpec, ...]:
    """``[sensing]``, ``[actuation]``, ``[plant]`` (defaults for every entry) and
    ``[[imperfection]]`` entries: ``name``, the same three tables, and ``seeds`` (one
    case per seed: it seeds the sensing noise and the plant's random draws)."""
    base = {k: top.get(k, {}, dict) for k in ("sensing", "actuation", "plant")}
    entries = top.get("imperfection", [], list)
    if not entries and not any(base.values()):
        return ()
    if not entries:
        entries = [{"name": "imperfect"}]
    nominal = model_params(model.builder, params_dict(model.params))
    out = []
    for i, entry in enumerate(entries):
        try:  # a mistake in one entry does not hide the next
            out.extend(_imperfection(entry, i, base, nominal, file))
        except ValueError as err:
            top.errors.add(str(err))
    names = [(imp.name, imp.seed) for imp in out]
    if len(set(names)) != len(names):
        raise ValueError(f"{file}: [[imperfection]] names repeat: {[n for n, _ in names]}")
    return tuple(out)


def _imperfection(entry, i: int, base: dict, nominal, file: str) -> list[ImperfectionSpec]:
    """One ``[[imperfection]]`` entry over the defaults ``base``, one spec per seed."""
    from lab.sim.imperfections import Actuation, Sensing, perturbed

    t = Table(entry, f"[[imperfection]] #{i + 1} ", file)
    name = t.get("name", None, str)
    if not name:
        raise t.err("name", "is missing: every imperfection needs a name")
    parts = {k: {**base[k], **t.get(k, {}, dict)} for k in base}
    seeds = t.get("seeds", [None], list)
    t.finish()
    out = []
    for seed in seeds:
        if seed is not None and not (is_kind(seed, int) and seed >= 0):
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
    return out


def _freeze_items(d: dict) -> Params:
    return tuple((k, freeze(v)) for k, v in sorted(d.items()))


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


def read_failure(top: Table) -> Params:
    """``[failure]``: the keywords of :class:`FailureCriteria`, checked by building it."""
    t = top.table("failure", "[failure] ")
    defaults = FailureCriteria().as_dict()
    values = {}
    for key, default in defaults.items():
        v = t.get(key, default)
        if key == "foot_m":
            if not (
                isinstance(v, (list, tuple)) and len(v) == 2 and all(is_kind(x, float) for x in v)
            ):
                t.bad(key, f"= {v!r} is not allowed: it must be [lo, hi] in metres")
                v = default
            v = [float(x) for x in v]
        elif key == "torso_above_horizontal":
            if not isinstance(v, bool):
                t.bad(key, f"= {v!r} is not allowed: it must be true or false")
                v = default
        elif key == "friction" and (v is None or v == "none"):
            v = None
        elif not is_kind(v, float):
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
    return freeze(values)
