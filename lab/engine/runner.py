"""The driver: studies planned into cases, run on an executor, stored, tabulated.

A study (:mod:`lab.engine.study`) is planned into case descriptions
(:mod:`lab.engine.plan`); they run on an executor (:mod:`lab.engine.executors`); the
driving process stores every result as it arrives (:class:`lab.engine.store.Store`), so
a killed run resumes without redoing finished cases, and builds the tidy tables
(:mod:`lab.engine.table`) from the stored results only, so a resumed, a repeated and a
distributed run give the same table.  Searches advance by :mod:`lab.engine.search`.
A Python study (:mod:`lab.engine.python_study`) is one case of its own kind, run and
stored the same way.  Writing the tables and plots is the caller's step
(:mod:`lab.run`).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import heapq
import time
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from lab.core.paper import paper_data
from lab.engine import python_study as P
from lab.engine import study as S
from lab.engine.cases import code_fingerprint, run_case
from lab.engine.executors import make_executor
from lab.engine.plan import (
    StudyRun,
    base_desc,
    bound_available,
    bound_desc,
    dist_desc,
    grid_disturbances,
)
from lab.engine.search import Search
from lab.engine.store import Store, case_key
from lab.engine.table import static_columns, study_table

# --- the driver --------------------------------------------------------------------


@dataclass
class RunStats:
    computed: int = 0
    from_store: int = 0
    errors: int = 0
    wall_s: float = 0.0
    executor: str = ""
    fingerprint: str = ""
    store: str = ""


class _Driver:
    """Submits cases in priority order, at most ``window`` at a time (None: all at
    once), so that a bisection step on the critical path does not wait behind a queue
    of coarse probes.  The order changes when a case runs, never its result."""

    def __init__(self, executor: cf.Executor, store: Store, progress, window: int | None):
        self.ex, self.store, self.bar, self.window = executor, store, progress, window
        self.queue: list[tuple[tuple, int, str]] = []
        self.seq = 0
        self.inflight: dict[str, cf.Future] = {}
        self.descs: dict[str, dict] = {}
        self.waiters: dict[str, list[Callable[[dict], None]]] = {}
        self.ready: deque = deque()
        self.known: dict[str, dict] = {}
        self.stats = RunStats()

    def request(
        self, desc, cb, study: str, role: str, c: S.ControllerSpec | None, priority=()
    ) -> None:
        key = case_key(desc)
        self.store.link(study, key, role, c.name if c else "", c.variant if c else "")
        rec = self.known.get(key) or self.store.get(key)
        if rec is not None:
            if key not in self.known:
                self.stats.from_store += 1
            self.known[key] = rec
            self.ready.append((cb, rec))
            return
        if key not in self.waiters:
            self.descs[key] = desc
            self.seq += 1
            heapq.heappush(self.queue, (tuple(priority), self.seq, key))
        self.waiters.setdefault(key, []).append(cb)

    def _fill(self) -> None:
        while self.queue and (self.window is None or len(self.inflight) < self.window):
            _, _, key = heapq.heappop(self.queue)
            self.inflight[key] = self.ex.submit(run_case, self.descs[key])

    def run(self) -> None:
        while True:
            while self.ready:
                cb, rec = self.ready.popleft()
                self.bar.update(1)  # one per request answered, stored or computed
                cb(rec)
            self.store.commit()
            self._fill()
            if not self.inflight:
                return
            done, _ = cf.wait(list(self.inflight.values()), return_when=cf.FIRST_COMPLETED)
            by_future = {f: k for k, f in self.inflight.items()}
            for fut in done:
                key = by_future[fut]
                del self.inflight[key]
                self._finish(key, fut)

    def _finish(self, key: str, fut: cf.Future) -> None:
        desc = self.descs.pop(key)
        try:
            rec = fut.result()
        except BrokenProcessPool as err:
            raise RuntimeError(
                "a worker process died (a crash inside a simulation?); the finished cases "
                f"are stored, so running again resumes: {err}"
            ) from err
        except Exception as err:  # noqa: BLE001 - e.g. a Dask worker lost: recorded
            rec = {
                "key": key,
                "status": "error",
                "result": None,
                "error": f"{type(err).__name__}: {err}",
                "trajectory": None,
                "wall_s": None,
                "worker": None,
            }
        self.store.put(rec, desc)
        self.stats.computed += 1
        if rec["status"] != "ok":
            self.stats.errors += 1
        # Decode what was stored, so a fresh result equals a resumed one bit for bit.
        rec = self.store.get(key)
        self.known[key] = rec
        for cb in self.waiters.pop(key, []):
            self.ready.append((cb, rec))


def plan_and_run(
    studies: list[S.Study],
    executor: cf.Executor,
    store: Store,
    progress: bool = False,
    window: int | None = None,
) -> tuple[dict[str, pd.DataFrame], RunStats]:
    """Run ``studies`` together on ``executor`` (their cases interleave, so the
    probes of different controllers and studies run in parallel); return a table per
    study and the run's statistics.

    Submission order (longest first, and the sequential bisection chains before the
    probes that can wait): bound computations, then sampled controllers' cases before
    continuous ones, bisection steps before coarse probes and grid trials."""
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    fingerprint = code_fingerprint()
    paper = paper_data()
    kinds = {}
    for st in studies:
        if st.kind != "python":
            kinds.update({(st.name, *k): v for k, v in S.check_runnable(st).items()})
    has_bound, why_no_bound = bound_available()

    runs: list[StudyRun] = [StudyRun(st) for st in studies]
    estimate = 0
    for r in runs:
        st = r.study
        if st.kind == "python":
            estimate += 1
            continue
        estimate += len(st.controllers) * max(1, len(st.imperfections)) * (
            len(grid_disturbances(st)) if st.search is None else Search(st.search).estimate()
        ) + int(st.bound.enabled and has_bound)
    tqdm.monitor_interval = 0  # no monitor thread: worker processes may be forked later
    bar = tqdm(total=estimate, disable=not progress, unit="case", desc="cases", leave=True)
    drv = _Driver(executor, store, bar, window)
    drv.stats.fingerprint = fingerprint

    for r in runs:
        st = r.study
        if st.kind == "python":  # one case: the module's run() in a worker
            row = {"_rec": None}
            r.rows.append(row)

            def on_python(rec, row=row):
                row["_rec"] = rec

            drv.request(P.case_desc(st, fingerprint), on_python, st.name, "python", None, (0,))
            continue
        if st.bound.enabled:
            if has_bound:
                r.bound = {"status": "pending"}

                def on_bound(rec, r=r):
                    r.bound = rec

                drv.request(bound_desc(st, fingerprint), on_bound, st.name, "bound", None, (0,))
            else:
                r.notes.append(
                    f"bound_Ns and fraction_of_bound are NaN: lab.recoverability_bound is "
                    f"not available ({why_no_bound})"
                )
        for c, imp in [(c, imp) for c in st.controllers for imp in st.imperfections or (None,)]:
            base = base_desc(st, c, fingerprint, imp)
            static = static_columns(st, c, paper, imp)
            rank = 1 if kinds[(st.name, c.name, c.variant)] == "sampled" else 2
            if st.search is None:
                for dist in grid_disturbances(st):
                    magnitude = ("impulse_Ns", "force_N", "duration_s")
                    row = {**static, **{k: v for k, v in dist.items() if k in magnitude}}
                    row["push_link"], row["push_at_frac"] = dist["link"], dist["at_frac"]
                    row["_rec"] = None
                    r.rows.append(row)

                    def on_trial(rec, row=row):
                        row["_rec"] = rec

                    drv.request(
                        {**base, "disturbance": dist}, on_trial, st.name, "trial", c, (rank, 1)
                    )
            else:
                search = Search(st.search)
                row = {**static, "_search": search, "_recs": {}, "_asked": set()}
                r.rows.append(row)
                r.searches.append((c, search, row))
                _advance(drv, st, c, search, row, base, rank)
    drv.run()
    bar.close()
    for r in runs:
        for c, search, _ in r.searches:
            if not search.done:  # a bug, never a result: say so rather than tabulate it
                raise RuntimeError(
                    f"study {r.study.name!r}: the search of {c.name} ({c.variant}) stopped "
                    f"unfinished: {search.summary()}"
                )

    tables = {}
    for r in runs:
        st = r.study
        tables[st.name] = P.table(st, r.rows[0]["_rec"]) if st.kind == "python" else study_table(r)
    drv.stats.wall_s = time.perf_counter() - t0
    drv.stats.store = str(store.path)
    return tables, drv.stats


def _advance(drv: _Driver, st: S.Study, c, search: Search, row: dict, base: dict, rank) -> None:
    """Request every case the search wants now; each answer advances it again."""
    stage = 0 if search.lo is not None else 1  # bisection steps before coarse probes
    for k in search.wanted():
        if k in row["_asked"]:
            continue
        row["_asked"].add(k)
        dist = dist_desc(st, impulse_Ns=search.value(k))

        def on_probe(rec, k=k):
            if k in search.results:
                return
            ok = rec["status"] == "ok" and bool(rec["result"]["survived"])
            err = None if rec["status"] == "ok" else (rec.get("error") or "error")
            row["_recs"][k] = rec
            search.feed(k, ok, err)
            if search.done:
                # The estimate assumed a full bisection; correct the bar's total.
                drv.bar.total += len(row["_asked"]) - search.estimate()
                drv.bar.refresh()
            else:
                _advance(drv, st, c, search, row, base, rank)

        drv.request({**base, "disturbance": dist}, on_probe, st.name, "probe", c, (rank, stage))


# --- the public face -----------------------------------------------------------------


def run_studies(
    studies: Iterable[str | Path | S.Study | P.PythonStudy],
    *,
    out: str | Path = "results",
    executor: cf.Executor | None = None,
    jobs: int | None = None,
    scheduler: str | None = None,
    progress: bool = False,
    retry_errors: bool = False,
    window: int | None = None,
) -> tuple[dict[str, pd.DataFrame], RunStats]:
    """Run several studies together, their cases stored in ``out/cases.sqlite``.
    Writing tables and plots is the caller's step (:func:`lab.run.run_studies`,
    :mod:`lab.reports.export`).

    ``executor`` (any :class:`concurrent.futures.Executor`) wins over ``jobs`` and
    ``scheduler``; with it, ``window`` bounds the cases submitted at once (None: no
    bound; an executor that runs cases at ``submit`` needs 1 for the store to see
    each case as it finishes).  A study is a TOML study's name or path, a Python
    study's name (:mod:`lab.engine.python_study`), or a loaded study.  Returns
    ``({study: table}, stats)``."""
    studies = [P.load_any(s) for s in studies]
    names = [s.name for s in studies]
    if len(set(names)) != len(names):
        raise ValueError(f"studies {names!r}: each study may be named once")
    out = Path(out)
    with Store(out) as store:
        if retry_errors:
            store.forget_errors()
        run_ids = {s.name: store.begin_run(s.name, s.as_dict()) for s in studies}
        if executor is not None:
            ctx = contextlib.nullcontext((executor, type(executor).__name__, window))
        else:
            ctx = make_executor(jobs, scheduler)
        status = "failed"
        t0 = time.perf_counter()
        try:
            with ctx as (ex, label, window):
                tables, stats = plan_and_run(studies, ex, store, progress=progress, window=window)
            stats.executor = label
            status = "done"
        finally:
            for s in studies:
                store.end_run(run_ids[s.name], time.perf_counter() - t0, status)
    return tables, stats


def run_study(study: str | Path | S.Study, **kw) -> pd.DataFrame:
    """Run one study (a shipped name such as ``"paper-fig6"``, a TOML path, or a
    :class:`lab.engine.study.Study`) and return its tidy table.  Keywords as
    :func:`run_studies` (``out``, ``executor``, ``jobs``, ``scheduler``, ``progress``)."""
    tables, _ = run_studies([study], **kw)
    return next(iter(tables.values()))
