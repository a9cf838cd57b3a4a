"""The one road: a study of any kind loaded, planned into cases, run, tabulated.

A study is a TOML grid or search (:mod:`lab.engine.study`), a Python study
(:mod:`lab.engine.python_study`) or an atlas (:mod:`lab.engine.atlas`).  Each kind
turns its study into a :class:`lab.engine.session.Plan` (:data:`PLANNERS`): the plan
asks the driver for case descriptions (:mod:`lab.engine.plan`), which run on an
executor (:mod:`lab.engine.executors`); the driving process stores every result as it
arrives (:class:`lab.engine.store.Store`), so a killed run resumes without redoing
finished cases, and builds the tables (:class:`lab.engine.table.StudyTable`) from the
stored results only, so a resumed, a repeated and a distributed run give the same
table.  Searches advance by :mod:`lab.engine.search`.  :func:`execute` writes no file
but the store; writing the tables and plots is :mod:`lab.run`'s step.
"""

from __future__ import annotations

import concurrent.futures as cf
from collections.abc import Callable, Iterable
from pathlib import Path

from lab.core.paper import paper_data
from lab.engine import atlas as A
from lab.engine import python_study as P
from lab.engine import study as S
from lab.engine.cases import code_fingerprint
from lab.engine.plan import (
    GridPart,
    SearchRow,
    StudyRun,
    base_desc,
    bound_available,
    bound_desc,
    dist_desc,
    grid_descs,
    grid_size,
)
from lab.engine.search import Search
from lab.engine.session import Driver, Plan, RunStats, run_plans
from lab.engine.store import Store
from lab.engine.table import StudyTable, static_columns, study_table

__all__ = ["PLANNERS", "RunStats", "execute", "execute_one", "load", "plan"]

AnyStudy = S.Study | P.PythonStudy | A.AtlasSpec


# --- a TOML study (grid or search) ---------------------------------------------------


class StudyPlan:
    """The plan of a TOML study: a grid's cases drawn lazily, each search advanced by
    its answers, the bound beside them.

    Submission order (longest first, and the sequential bisection chains before the
    probes that can wait): the exclusive cases (``[timing] exclusive``), one at a time
    with nothing beside them, then bound computations, then sampled controllers' cases
    before continuous ones, bisection steps before coarse probes and grid trials."""

    def __init__(self, study: S.Study, fingerprint: str):
        self.study, self.name, self.fp = study, study.name, fingerprint
        self.kinds = S.check_runnable(study)  # built once when loaded runnable
        self.has_bound, self.why_no_bound = bound_available()
        self.run = StudyRun(study)

    def resolved(self) -> dict:
        return self.study.as_dict()

    def estimate(self) -> int:
        st = self.study
        per = grid_size(st) if st.search is None else Search(st.search).estimate()
        n = len(st.controllers) * max(1, len(st.imperfections)) * per
        return n + int(st.bound.enabled and self.has_bound)

    def start(self, drv: Driver) -> None:
        st, r, fp = self.study, self.run, self.fp
        paper = paper_data()
        if st.bound.enabled:
            if self.has_bound:
                r.bound = {"status": "pending"}

                def on_bound(rec):
                    r.bound = rec

                drv.request(bound_desc(st, fp), on_bound, st.name, "bound", priority=(0,))
            else:
                r.notes.append(
                    f"bound_Ns and fraction_of_bound are NaN: lab.recoverability_bound is "
                    f"not available ({self.why_no_bound})"
                )
        for c in st.controllers:
            delay = S.latency_delay_periods(st, c)
            if delay is not None:
                r.notes.append(
                    f"{c.name} ({c.variant}): delay_periods = {delay}, the declared latency "
                    f"{st.timing.latency!r} in whole control periods (not set in the study; "
                    "set it to choose otherwise)"
                )
        for c, imp in [(c, imp) for c in st.controllers for imp in st.imperfections or (None,)]:
            base = base_desc(st, c, fp, imp)
            static, number = static_columns(st, c, paper, imp)
            who = (c.name, c.variant)
            rank = 1 if self.kinds[who] == "sampled" else 2
            alone = st.timing is not None and c.name in st.timing.exclusive
            if alone:
                rank = -1  # first, one at a time, before anything runs beside them
            if st.search is None:
                r.grids.append(GridPart(static, number, base))
                drv.request_all(grid_descs(base, st), st.name, "trial", who, (rank, 1), alone)
            else:
                row = SearchRow(static, number, Search(st.search), who)
                r.searches.append(row)
                _advance(drv, st, row, base, rank, alone)

    def table(self, store: Store) -> StudyTable:
        for row in self.run.searches:
            if not row.search.done:  # a bug, never a result: say so rather than tabulate it
                raise RuntimeError(
                    f"study {self.name!r}: the search of {row.who[0]} ({row.who[1]}) stopped "
                    f"unfinished: {row.search.summary()}"
                )
        return study_table(self.run, store)


def _advance(drv: Driver, st: S.Study, row: SearchRow, base: dict, rank, alone=False) -> None:
    """Request every case the search wants now; each answer advances it again.

    Probes of the same rank go breadth first: the first probe of every controller, then
    the second of every one, and so on, so that the workers compile different
    controllers' rollouts side by side rather than the same one twice at once."""
    search = row.search
    stage = 0 if search.lo is not None else 1  # bisection steps before coarse probes
    for i, k in enumerate(search.wanted()):
        if k in row.asked:
            continue
        row.asked.add(k)
        dist = dist_desc(st, impulse_Ns=search.value(k))

        def on_probe(rec, k=k):
            if k in search.results:
                return
            ok = rec["status"] == "ok" and bool(rec["result"]["survived"])
            err = None if rec["status"] == "ok" else (rec.get("error") or "error")
            row.records[k] = rec
            search.feed(k, ok, err)
            if search.done:
                # The estimate assumed a full bisection; correct the bar's total.
                drv.bar.total += len(row.asked) - search.estimate()
                drv.bar.refresh()
            else:
                _advance(drv, st, row, base, rank, alone)

        desc = {**base, "disturbance": dist}
        drv.request(desc, on_probe, st.name, "probe", row.who, (rank, stage, i), alone)


# --- every kind ----------------------------------------------------------------------

# study type -> its plan, (study, code fingerprint) -> Plan
PLANNERS: dict[type, Callable[[AnyStudy, str], Plan]] = {
    S.Study: StudyPlan,
    P.PythonStudy: P.PythonPlan,
    A.AtlasSpec: A.AtlasPlan,
}


def load(name_or_path, *, runnable: bool = True) -> AnyStudy:
    """A loaded study of any kind (returned as it is), an atlas's name or TOML file, a
    Python study's name, or a TOML study's name or path (``runnable``: its controllers
    checked with its schema, every mistake named together)."""
    if isinstance(name_or_path, tuple(PLANNERS)):
        return name_or_path
    try:
        atlas = A.is_atlas(name_or_path)
    except (OSError, ValueError):  # not readable TOML: the study loader names the mistake
        atlas = False
    if atlas:
        return A.load(name_or_path)
    return P.load_any(name_or_path, runnable=runnable)


def plan(study: AnyStudy, fingerprint: str) -> Plan:
    """The plan of ``study``, whatever its kind."""
    return PLANNERS[type(study)](study, fingerprint)


def execute(
    studies: Iterable[str | Path | AnyStudy],
    *,
    out: str | Path = "results",
    executor: cf.Executor | None = None,
    jobs: int | None = None,
    scheduler: str | None = None,
    progress: bool = False,
    retry_errors: bool = False,
    window: int | None = None,
) -> tuple[dict[str, StudyTable], RunStats]:
    """Run several studies of any kind together in one session, their cases stored in
    ``out/cases.sqlite`` (and no other file written: :func:`lab.run.run_studies` writes
    the reports).  Their cases interleave, so the probes of different controllers and
    studies run in parallel.

    ``executor`` (any :class:`concurrent.futures.Executor`) wins over ``jobs`` and
    ``scheduler``; with it, ``window`` bounds the cases submitted at once (None: no
    bound; an executor that runs cases at ``submit`` needs 1 for the store to see
    each case as it finishes).  Returns ``({study: StudyTable}, stats)``."""
    studies = [load(s) for s in studies]
    fingerprint = code_fingerprint()
    plans = [plan(s, fingerprint) for s in studies]
    return run_plans(
        plans,
        out=out,
        executor=executor,
        jobs=jobs,
        scheduler=scheduler,
        progress=progress,
        retry_errors=retry_errors,
        window=window,
        fingerprint=fingerprint,
    )


def execute_one(study: str | Path | AnyStudy, **kw) -> StudyTable:
    """:func:`execute` of one study: its :class:`lab.engine.table.StudyTable`."""
    tables, _ = execute([study], **kw)
    return next(iter(tables.values()))
