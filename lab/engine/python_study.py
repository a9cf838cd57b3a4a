"""Python studies: studies the TOML schema cannot express, run by the same engine.

A Python study is a module of ``studies/`` with

* ``STUDIES``: ``{name: {"title": ..., ...}}``, the studies it defines;
* ``COLUMNS``: the keys of a summary, in table order;
* ``MODEL``: the builder of :mod:`lab.core.models` its trajectories are of (the
  reports draw its stick figures with it), ``FOOT_M``: the foot they draw;
* ``run(name, **variant) -> {"summary": {...}, "trajectory": Trajectory, ...}``;
* optionally ``CASES``: ``{name: [variant, ...]}``, one case (and one table row) per
  variant, so that a long study's rows run in parallel and resume one by one; a
  study's ``STUDIES`` entry may name its ``plots`` (default ``["tracking"]``).

The engine plans one case per variant (kind ``"python"``: module, study, variant,
code fingerprint), a worker calls ``run`` (:func:`lab.engine.cases.run_case`), the store
keeps the summary and the trajectory frame, and the table is one row per case,
``study`` and the summary in ``COLUMNS`` order, built from the stored results only.
So a Python study resumes from the store, has a manifest and is reported like a TOML
study.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field

import pandas as pd

from lab.core.paper import ROOT
from lab.engine import study as S
from lab.engine.table import StudyTable

# name -> the module of ``studies/`` that defines it
PY_STUDIES = {
    "paper-fig13-14": "studies.model_tracking",
    "paper-fig15": "studies.model_tracking",
    "humanoid-fig6": "studies.humanoid_fig6",
}
# [s] trajectory frames every record (1 ms): the tracking figures resolve the robot's
# CoP excursion, which lasts a few tenths of a second.
TRAJECTORY_DT_S = 1e-3


@dataclass(frozen=True)
class PythonStudy:
    """A study run by a module's ``run(name, **variant)``."""

    name: str
    title: str
    module: str
    model: S.ModelSpec
    failure: S.Params = (("foot_m", (-0.1, 0.1)),)  # the real foot the reports draw
    variant: S.Params = ()  # keywords of run(); () is the paper's reading
    output: S.OutputSpec = field(
        default_factory=lambda: S.OutputSpec(
            trajectories=True, trajectory_dt_s=TRAJECTORY_DT_S, plots=("tracking",)
        )
    )
    description: str = ""
    cases: tuple = ()  # the variants of the module's CASES, each a Params; () = one case

    kind = "python"

    @property
    def path(self) -> str:
        return str(ROOT / (self.module.replace(".", "/") + ".py"))

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "title": self.title,
            "kind": self.kind,
            "module": self.module,
            "model": {"builder": self.model.builder, "params": S.params_dict(self.model.params)},
            "variant": S.params_dict(self.variant),
            "failure": S.params_dict(self.failure),
            "output": {
                "trajectories": self.output.trajectories,
                "trajectory_dt_s": self.output.trajectory_dt_s,
                "latex": self.output.latex,
                "plots": list(self.output.plots),
            },
        }


def available() -> list[str]:
    return sorted(PY_STUDIES)


def load(name: str) -> PythonStudy:
    """The Python study ``name`` (one of :data:`PY_STUDIES`)."""
    if name not in PY_STUDIES:
        raise ValueError(f"python study = {name!r} is not defined; available: {available()}")
    mod = importlib.import_module(PY_STUDIES[name])
    spec = mod.STUDIES[name]
    plots = tuple(spec.get("plots", ("tracking",)))
    return PythonStudy(
        name=name,
        title=spec["title"],
        module=PY_STUDIES[name],
        model=S.ModelSpec(mod.MODEL),
        failure=(("foot_m", tuple(float(x) for x in mod.FOOT_M)),),
        output=S.OutputSpec(
            trajectories="tracking" in plots, trajectory_dt_s=TRAJECTORY_DT_S, plots=plots
        ),
        description=(mod.__doc__ or "").strip().splitlines()[0],
        cases=tuple(S.freeze(v) for v in getattr(mod, "CASES", {}).get(name, ())),
    )


def load_any(name_or_path, *, runnable: bool = False) -> S.Study | PythonStudy:
    """A study object, a Python study's name, or a TOML study's name or path
    (``runnable``: a TOML study's controllers checked with its schema, :func:`S.load`)."""
    if isinstance(name_or_path, (S.Study, PythonStudy)):
        return name_or_path
    if isinstance(name_or_path, str) and name_or_path in PY_STUDIES:
        return load(name_or_path)
    try:
        return S.load(name_or_path, runnable=runnable)
    except ValueError as err:
        if "is not defined" in str(err):  # a name: say which Python studies there are
            raise ValueError(f"{err}; Python studies: {', '.join(available())}") from None
        raise


def case_desc(study: PythonStudy, fingerprint: str, variant: S.Params | None = None) -> dict:
    return {
        "kind": "python",
        "module": study.module,
        "study": study.name,
        "variant": S.params_dict(study.variant if variant is None else variant),
        "trajectory_dt_s": study.output.trajectory_dt_s if study.output.trajectories else None,
        "code": fingerprint,
    }


class PythonPlan:
    """The plan of a Python study: its one case, the module's ``run()`` in a worker
    (:class:`lab.engine.session.Plan`)."""

    def __init__(self, study: PythonStudy, fingerprint: str):
        self.study, self.name, self.fp = study, study.name, fingerprint
        self.variants = study.cases or (study.variant,)
        self.records: list[dict | None] = [None] * len(self.variants)

    @property
    def record(self) -> dict | None:
        """The one case's record (a study of one case)."""
        return self.records[0]

    def resolved(self) -> dict:
        return self.study.as_dict()

    def estimate(self) -> int:
        return len(self.variants)

    def start(self, drv) -> None:
        for i, variant in enumerate(self.variants):

            def on_case(rec, i=i):
                self.records[i] = rec

            desc = case_desc(self.study, self.fp, variant)
            drv.request(desc, on_case, self.name, "python", priority=(0, i))

    def table(self, store=None) -> StudyTable:
        return table(self.study, self.records)


def table(study: PythonStudy, recs) -> StudyTable:
    """One row per case: ``study`` and the stored summary in the module's ``COLUMNS``
    order (keys it does not list follow, sorted); an errored case gives ``error``.
    ``recs``: the cases' records in order (a single record: a study of one case)."""
    recs = list(recs) if isinstance(recs, (list, tuple)) else [recs]
    order = list(importlib.import_module(study.module).COLUMNS)
    rows = []
    for rec in recs:
        row = {"study": study.name}
        if rec is not None and rec["status"] == "ok":
            result = rec["result"]
            row.update({k: result[k] for k in order + sorted(set(result) - set(order))
                        if k in result})  # fmt: skip
        else:
            first = ((rec or {}).get("error") or "not run").splitlines()[0]
            row.update(recovered=False, error=first)
        rows.append(row)
    keys = [rec["key"] for rec in recs if rec is not None]
    errors = sum(int(rec is not None and rec["status"] != "ok") for rec in recs)
    return StudyTable(pd.DataFrame(rows), [], keys, errors, study.kind)
