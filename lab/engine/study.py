"""Declared studies: one TOML file each (``studies/<name>.toml``), loaded and validated
once into the frozen dataclasses of :mod:`lab.engine.spec`.

The schema, every section and key with its default, is written once, in
``docs/study-schema.md``; :mod:`lab.engine.sections` reads one section each (and
:mod:`lab.engine.controller_params` the ``[[controller]]`` entries).  An unknown key or
a bad value is a mistake naming the file, the key, the value and what is allowed, and
every mistake of the file is reported in one ``ValueError``.  ``runnable=True`` also
checks the controllers against the registry, their parameter names and values (each
built once on the study's model), in the same list, so that a schema mistake and a
controller mistake are named together; the study keeps what that found, and
:func:`check_runnable` does not build its controllers again.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

from lab.core.failure import FailureCriteria
from lab.core.paper import package_dir
from lab.engine import sections as R
from lab.engine.checks import MAX_GRID_POINTS, Errors, Table, magnitudes  # noqa: F401
from lab.engine.controller_params import (  # noqa: F401 - the study's public face
    check_controllers,
    check_runnable,
    latency_delay_periods,
    read_controllers,
    resolved_controller_params,
)
from lab.engine.spec import (  # noqa: F401 - the study's public face
    CRITERIA,
    DISTURBANCE_KINDS,
    MODEL_BUILDERS,
    PLOT_KINDS,
    STANDARD_T_FINAL_S,
    BoundSpec,
    ControllerSpec,
    DisturbanceSpec,
    ImperfectionSpec,
    ModelSpec,
    OutputSpec,
    Params,
    SearchSpec,
    SimulationSpec,
    Study,
    TimingSpec,
    freeze,
    params_dict,
    thaw,
)

STUDY_DIR = package_dir("studies", "studies")  # studies/*.toml, in the source tree or installed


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


def read_toml(path: str | Path) -> dict:
    """The parsed TOML of ``path``; a file that cannot be read or parsed is a
    ``ValueError`` naming it."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML: {err}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: cannot be read: {err}") from None


def load(name_or_path: str | Path, *, runnable: bool = False) -> Study:
    """Load and validate a study file (``runnable``: its controllers too)."""
    path = study_path(name_or_path)
    return from_dict(read_toml(path), file=str(path), default_name=path.stem, runnable=runnable)


def from_dict(
    data: dict, file: str = "<dict>", default_name: str = "study", *, runnable: bool = False
) -> Study:
    """Validate a study given as a dict (the parsed TOML).

    Every section is checked even after a mistake in another; the ``ValueError`` lists
    every mistake found, one line each.  A check across sections (e.g. ``[search]``
    with ``[disturbance]``) runs only when the sections it reads had no mistakes, so
    that a mistake is not reported twice.  ``runnable``: the controllers are checked
    against the registry as well (:func:`check_controllers`): their names and
    parameter names whenever ``[study]`` and ``[[controller]]`` had no mistakes, their
    values (by building each once) when ``[model]``, ``[failure]`` and ``[timing]``
    had none either."""
    errors = Errors(file)
    top = Table(data, "", file, errors)
    sec = errors.section
    name, title, description, plugins = sec(
        "study",
        R.read_study_header,
        top,
        default_name,
        fallback=(default_name, default_name, "", ()),
    )
    model = sec("model", R.read_model, top, fallback=ModelSpec())
    sim = sec("simulation", R.read_simulation, top, fallback=SimulationSpec())
    worlds = sec("world", R.read_worlds, top, sim, fallback=())
    contact = sec("contact", R.read_contact, top, sim, errors.ok("simulation"), worlds)
    failure = sec("failure", R.read_failure, top, fallback=freeze(FailureCriteria().as_dict()))
    dist = sec("disturbance", R.read_disturbance, top, fallback=DisturbanceSpec())
    search = sec("search", R.read_search, top)
    if errors.ok("disturbance", "search"):
        sec("disturbance", R.check_search_and_disturbance, search, dist, file)
    bound = sec("bound", R.read_bound, top, fallback=BoundSpec())
    output = sec("output", R.read_output, top, fallback=OutputSpec())
    controllers = sec("controller", read_controllers, top, model, fallback=())
    imperfections = sec("imperfection", R.read_imperfections, top, model, file, fallback=())
    timing = sec("timing", R.read_timing, top, controllers)
    top.finish()
    study = Study(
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
        contact=contact,
        worlds=worlds,
    )
    # the controllers: by name whenever their entries and plug-ins read well, built on
    # the model only when the sections they are built from read well too
    if runnable and errors.ok("study", "controller"):
        build = errors.ok("model", "failure", "timing")
        kinds = check_controllers(study, errors, build=build)
        study = dataclasses.replace(study, controller_kinds=tuple(sorted(kinds.items())))
    errors.raise_if_any()
    return in_worlds(study)


def in_worlds(study: Study) -> Study:
    """Each ``[[controller]]`` entry once per ``[[world]]``, its variant naming the
    world (``"lab rule"``, or ``"lookahead 1.0 s, mujoco physics"``); the study as it
    is without worlds."""
    if not study.worlds:
        return study

    def variant(c, w):
        return w.label if c.variant == "default" else f"{c.variant}, {w.label}"

    entries = [(c, w) for c in study.controllers for w in study.worlds]
    kinds = dict(study.controller_kinds)
    return dataclasses.replace(
        study,
        controllers=tuple(
            dataclasses.replace(c, variant=variant(c, w), world=w) for c, w in entries
        ),
        controller_kinds=tuple(
            sorted(
                ((c.name, variant(c, w)), kinds[(c.name, c.variant)])
                for c, w in entries
                if (c.name, c.variant) in kinds
            )
        ),
    )
