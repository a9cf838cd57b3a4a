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
from collections.abc import Callable, Iterable, Iterator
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
    grid_descs,
    grid_size,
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


@dataclass
class _Source:
    """Cases drawn one at a time as they are submitted (a grid), none with a callback:
    their results are read back from the store by the table."""

    descs: Iterator[dict]
    study: str
    role: str
    c: S.ControllerSpec | None
    exclusive: bool = False


class _Driver:
    """Submits cases in priority order, at most ``window`` at a time (None: all at
    once), so that a bisection step on the critical path does not wait behind a queue
    of coarse probes.  The order changes when a case runs, never its result.

    Its memory is bounded by the window, not by the number of cases: a result is
    stored as it arrives and then dropped (its trajectory with it); a callback gets the
    record read back from the store; a grid is a lazy :class:`_Source`; per case it
    keeps only a 64-bit digest of the keys answered, to count stored cases once.

    An ``exclusive`` case (``[timing] exclusive``) runs with nothing else of the run
    beside it: it is submitted only when no case is in flight, and none is submitted
    while it runs.  The schedule changes, never a result."""

    def __init__(self, executor: cf.Executor, store: Store, progress, window: int | None):
        self.ex, self.store, self.bar, self.window = executor, store, progress, window
        self.queue: list[tuple[tuple, int, str | _Source]] = []
        self.seq = 0
        self.inflight: dict[str, cf.Future] = {}
        self.descs: dict[str, dict] = {}  # of the cases queued or in flight only
        self.waiters: dict[str, list[Callable[[dict], None] | None]] = {}
        self.ready: deque = deque()
        self.answered: set[int] = set()  # digests of the keys computed or read this run
        self.exclusive: set[str] = set()  # keys of the exclusive cases queued or in flight
        self.stats = RunStats()

    def _first_answer(self, key: str) -> bool:
        """True the first time ``key`` is answered in this run."""
        digest = int(key[:16], 16)  # 64 bits of a SHA-256: a collision only miscounts
        if digest in self.answered:
            return False
        self.answered.add(digest)
        return True

    def request(
        self,
        desc,
        cb,
        study: str,
        role: str,
        c: S.ControllerSpec | None,
        priority=(),
        exclusive: bool = False,
    ) -> None:
        """Ask for the case ``desc``; ``cb(record)`` is called with its stored record
        (``cb`` None: nobody waits for it, the table reads it from the store)."""
        key = self._link(desc, study, role, c)
        if self._answer_stored(key, cb):
            return
        if key not in self.waiters:
            self.descs[key] = desc
            self.seq += 1
            heapq.heappush(self.queue, (tuple(priority), self.seq, key))
        if exclusive:
            self.exclusive.add(key)
        self.waiters.setdefault(key, []).append(cb)

    def request_all(
        self,
        descs: Iterable[dict],
        study: str,
        role: str,
        c: S.ControllerSpec | None,
        priority=(),
        exclusive: bool = False,
    ) -> None:
        """Ask for every case of ``descs``, drawn lazily when they are submitted, with
        no callback (as :meth:`request` with ``cb`` None, in this order)."""
        self.seq += 1
        source = _Source(iter(descs), study, role, c, exclusive)
        heapq.heappush(self.queue, (tuple(priority), self.seq, source))

    def _link(self, desc, study, role, c) -> str:
        key = case_key(desc)
        self.store.link(study, key, role, c.name if c else "", c.variant if c else "")
        return key

    def _answer_stored(self, key: str, cb) -> bool:
        if cb is None:
            if not self.store.has(key):
                return False
            if self._first_answer(key):
                self.stats.from_store += 1
            self.bar.update(1)
            return True
        rec = self.store.get(key)
        if rec is None:
            return False
        if self._first_answer(key):
            self.stats.from_store += 1
        self.ready.append((cb, rec))
        return True

    def _may_submit(self, exclusive: bool) -> bool:
        """May a case (``exclusive`` or not) start now?"""
        if any(k in self.exclusive for k in self.inflight):
            return False  # an exclusive case runs alone
        return not (exclusive and self.inflight)

    def _submit(self, key: str, desc: dict) -> None:
        # No write transaction stays open while a case runs (an in-process executor runs
        # it inside submit): another run on the same folder can take the store between.
        self.store.commit()
        self.inflight[key] = self.ex.submit(run_case, desc)

    def _fill(self) -> None:
        while self.queue and (self.window is None or len(self.inflight) < self.window):
            _, _, item = self.queue[0]
            if isinstance(item, str):
                if not self._may_submit(item in self.exclusive):
                    return
                heapq.heappop(self.queue)
                self._submit(item, self.descs[item])
                continue
            if not self._may_submit(item.exclusive):
                return
            desc = next(item.descs, None)
            if desc is None:
                heapq.heappop(self.queue)
                continue
            key = self._link(desc, item.study, item.role, item.c)
            if self._answer_stored(key, None):
                continue
            if key not in self.waiters:  # not already queued or in flight: submit now
                self.descs[key] = desc
                if item.exclusive:
                    self.exclusive.add(key)
                self._submit(key, desc)
            self.waiters.setdefault(key, []).append(None)

    def run(self) -> None:
        while True:
            while self.ready:
                cb, rec = self.ready.popleft()
                self.bar.update(1)  # one per request answered, stored or computed
                cb(rec)
            self.store.commit()
            self._fill()
            if not self.inflight:
                if self.ready:  # answered from the store while filling
                    continue
                return
            done, _ = cf.wait(list(self.inflight.values()), return_when=cf.FIRST_COMPLETED)
            by_future = {f: k for k, f in self.inflight.items()}
            for fut in done:
                key = by_future[fut]
                del self.inflight[key]
                self._finish(key, fut)
            del done, by_future

    def _finish(self, key: str, fut: cf.Future) -> None:
        desc = self.descs.pop(key)
        self.exclusive.discard(key)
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
        self._first_answer(key)
        del rec, desc  # the result (and its trajectory) lives in the store only
        waiters = self.waiters.pop(key, [])
        # Decode what was stored, so a fresh result equals a resumed one bit for bit.
        rec = self.store.get(key) if any(cb is not None for cb in waiters) else None
        for cb in waiters:
            if cb is None:
                self.bar.update(1)
            else:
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
    probes that can wait): the exclusive cases (``[timing] exclusive``), one at a time
    with nothing beside them, then bound computations, then sampled controllers' cases
    before continuous ones, bisection steps before coarse probes and grid trials."""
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
            grid_size(st) if st.search is None else Search(st.search).estimate()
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
            alone = st.timing is not None and c.name in st.timing.exclusive
            if alone:
                rank = -1  # first, one at a time, before anything runs beside them
            if st.search is None:
                r.grids.append((static, base))
                drv.request_all(grid_descs(base, st), st.name, "trial", c, (rank, 1), alone)
            else:
                search = Search(st.search)
                row = {**static, "_search": search, "_recs": {}, "_asked": set()}
                r.rows.append(row)
                r.searches.append((c, search, row))
                _advance(drv, st, c, search, row, base, rank, alone)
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
        tables[st.name] = (
            P.table(st, r.rows[0]["_rec"]) if st.kind == "python" else study_table(r, store)
        )
    drv.stats.wall_s = time.perf_counter() - t0
    drv.stats.store = str(store.path)
    return tables, drv.stats


def _advance(
    drv: _Driver, st: S.Study, c, search: Search, row: dict, base: dict, rank, alone=False
) -> None:
    """Request every case the search wants now; each answer advances it again.

    Probes of the same rank go breadth first: the first probe of every controller, then
    the second of every one, and so on, so that the workers compile different
    controllers' rollouts side by side rather than the same one twice at once."""
    stage = 0 if search.lo is not None else 1  # bisection steps before coarse probes
    for i, k in enumerate(search.wanted()):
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
                _advance(drv, st, c, search, row, base, rank, alone)

        drv.request(
            {**base, "disturbance": dist}, on_probe, st.name, "probe", c, (rank, stage, i), alone
        )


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
