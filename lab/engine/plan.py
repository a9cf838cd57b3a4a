"""Plans: what a study asks for, as case descriptions (:mod:`lab.engine.cases`)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

from lab.engine import study as S
from lab.engine.search import Search

# --- plans: what a study asks for -----------------------------------------------------


def model_label(spec: S.ModelSpec) -> str:
    p = S.params_dict(spec.params)
    if not p:
        return spec.builder
    return f"{spec.builder}({','.join(f'{k}={v}' for k, v in p.items())})"


def base_desc(
    study: S.Study, c: S.ControllerSpec, fingerprint: str, imp: S.ImperfectionSpec | None = None
) -> dict:
    desc = {
        "kind": "trial",
        "model": {"builder": study.model.builder, "params": S.params_dict(study.model.params)},
        "controller": {"name": c.name, "params": S.resolved_controller_params(study, c)},
        "simulation": {
            "t_final_s": study.simulation.t_final_s,
            "dt_s": study.simulation.dt_s,
            "record_dt_s": study.simulation.record_dt_s,
            "engine": study.world(c).engine,
            "criterion": study.world(c).criterion,
        },
        "failure": S.params_dict(study.failure),
        "trajectory_dt_s": study.output.trajectory_dt_s if study.output.trajectories else None,
        "code": fingerprint,
    }
    if study.contact is not None and study.world(c).engine != "lab":
        desc["contact"] = S.params_dict(study.contact)  # a foot body: its contact is the case's
    if study.plugins:  # the worker imports them before building the controller
        desc["plugins"] = list(study.plugins)
    # Only non-empty imperfections enter the description: an ideal entry is then the
    # very same case as in an ideal study (same key, same stored result).
    if imp is not None:
        for part in ("sensing", "actuation", "plant"):
            if getattr(imp, part):
                desc[part] = S.params_dict(getattr(imp, part))
    # Likewise only a latency that is not the ideal one: an ideal trial is the same case.
    if study.timing is not None and study.timing.latency != "ideal":
        desc["timing"] = {"latency": study.timing.latency}
    return desc


def dist_desc(study: S.Study, link=None, at_frac=None, **magnitude) -> dict:
    d = study.disturbance
    return {
        "kind": d.kind,
        "link": d.link if link is None else link,
        "at_frac": d.at_frac if at_frac is None else at_frac,
        "t_s": d.t_s,
        **magnitude,
        **({} if d.pulse_s is None else {"pulse_s": d.pulse_s}),
    }


def iter_grid_disturbances(study: S.Study) -> Iterator[dict]:
    """Every grid case, one at a time: each push point, each direction, each
    magnitude (a long grid is drawn as it runs, never held as a list)."""
    d = study.disturbance
    for link, at in d.where():
        for sign in d.directions:
            if d.kind == "impulse":
                for x in d.impulse_Ns:
                    yield dist_desc(study, link, at, impulse_Ns=sign * x)
            else:
                for f in d.force_N:
                    for t in d.duration_s:
                        yield dist_desc(study, link, at, force_N=sign * f, duration_s=t)


def grid_size(study: S.Study) -> int:
    """How many cases :func:`iter_grid_disturbances` yields."""
    d = study.disturbance
    per_sign = len(d.impulse_Ns) if d.kind == "impulse" else len(d.force_N) * len(d.duration_s)
    return len(list(d.where())) * len(d.directions) * per_sign


def grid_disturbances(study: S.Study) -> list[dict]:
    """Every grid case: each push point, each direction, each magnitude."""
    return list(iter_grid_disturbances(study))


def grid_descs(base: dict, study: S.Study) -> Iterator[dict]:
    """The case descriptions of a grid, ``base`` with each grid disturbance."""
    for dist in iter_grid_disturbances(study):
        yield {**base, "disturbance": dist}


def bound_available() -> tuple[bool, str]:
    """(True, "") if :func:`lab.analysis.bound.recoverability_bound` imports, else
    (False, why): a broken optional dependency of the bound must not stop a study."""
    import importlib

    try:
        mod = importlib.import_module("lab.analysis.bound")
    except Exception as err:  # noqa: BLE001 - another module's problem, reported
        return False, f"lab.analysis.bound does not import: {type(err).__name__}: {err}"
    if not hasattr(mod, "recoverability_bound"):
        return False, "lab.analysis.bound has no recoverability_bound"
    return True, ""


def bound_desc(study: S.Study, fingerprint: str) -> dict:
    d = study.disturbance
    return {
        "kind": "bound",
        "model": {"builder": study.model.builder, "params": S.params_dict(study.model.params)},
        "disturbance_point": {"link": d.link, "at_frac": d.at_frac},
        "failure": S.params_dict(study.failure),
        "params": S.params_dict(study.bound.params),
        "code": fingerprint,
    }


@dataclass(frozen=True)
class PaperNumber:
    """The paper's largest survivable impulse for a row, and where it comes from."""

    value: float
    note: str


@dataclass(frozen=True)
class GridPart:
    """One controller and imperfection of a grid: its static columns, the paper's
    number and the base description its cases add a disturbance to."""

    static: dict
    paper: PaperNumber
    base: dict


@dataclass
class SearchRow:
    """One controller and imperfection of a search: its static columns, the paper's
    number, the search, the stored record of each grid index answered and the indices
    asked for."""

    static: dict
    paper: PaperNumber
    search: Search
    who: tuple[str, str]
    records: dict[int, dict] = field(default_factory=dict)
    asked: set[int] = field(default_factory=set)


@dataclass
class StudyRun:
    """The driver's bookkeeping for one study: nothing per grid case.  A grid is
    kept as a :class:`GridPart` per controller and imperfection; its cases are
    regenerated from the plan (:func:`grid_descs`) when they are submitted and again
    when the table reads them from the store."""

    study: S.Study
    grids: list[GridPart] = field(default_factory=list)
    searches: list[SearchRow] = field(default_factory=list)
    bound: dict | None = None
    notes: list[str] = field(default_factory=list)
