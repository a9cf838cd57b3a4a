"""The run session every kind of study shares: one store, one executor, one driver.

A study of any kind (a TOML grid or search, a Python study, the atlas) is turned into
a :class:`Plan` by its kind (:data:`lab.engine.runner.PLANNERS`): a plan asks the
:class:`Driver` for cases (its callbacks may ask for more), and once the driver has
answered every request it tabulates from the store (:class:`lab.engine.table.StudyTable`).
:func:`run_plans` is the session: the store opened once, each study's run recorded in
it, the executor made, the plans started together (their cases interleave), the driver
run, the tables built.  Nothing here knows what kind a study is.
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
from typing import Protocol

from lab.engine.cases import code_fingerprint, run_case
from lab.engine.executors import make_executor
from lab.engine.store import Store, case_key
from lab.engine.table import StudyTable

# (controller, variant) a case is linked to in the store ("", "" for none)
Who = tuple[str, str]
NOBODY: Who = ("", "")


@dataclass
class RunStats:
    computed: int = 0
    from_store: int = 0
    errors: int = 0
    wall_s: float = 0.0
    executor: str = ""
    fingerprint: str = ""
    store: str = ""


class Plan(Protocol):
    """One study's part of a run (what every kind of study implements)."""

    name: str

    def resolved(self) -> dict:
        """The resolved study, recorded with the run in the store."""

    def estimate(self) -> int:
        """Cases it expects to ask for (the progress bar's total)."""

    def start(self, driver: Driver) -> None:
        """Ask the driver for its first cases."""

    def table(self, store: Store) -> StudyTable:
        """Its table and notes, from the store, once the driver has answered it."""


@dataclass
class _Source:
    """Cases drawn one at a time as they are submitted (a grid), none with a callback:
    their results are read back from the store by the table."""

    descs: Iterator[dict]
    study: str
    role: str
    who: Who
    exclusive: bool = False


class Driver:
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
        desc: dict,
        cb: Callable[[dict], None] | None,
        study: str,
        role: str,
        who: Who = NOBODY,
        priority=(),
        exclusive: bool = False,
    ) -> None:
        """Ask for the case ``desc``; ``cb(record)`` is called with its stored record
        (``cb`` None: nobody waits for it, the table reads it from the store)."""
        key = self._link(desc, study, role, who)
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
        who: Who = NOBODY,
        priority=(),
        exclusive: bool = False,
    ) -> None:
        """Ask for every case of ``descs``, drawn lazily when they are submitted, with
        no callback (as :meth:`request` with ``cb`` None, in this order)."""
        self.seq += 1
        source = _Source(iter(descs), study, role, who, exclusive)
        heapq.heappush(self.queue, (tuple(priority), self.seq, source))

    def _link(self, desc: dict, study: str, role: str, who: Who) -> str:
        key = case_key(desc)
        self.store.link(study, key, role, *who)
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
            key = self._link(desc, item.study, item.role, item.who)
            if self._answer_stored(key, None):
                continue
            if key not in self.waiters:  # not already queued or in flight: submit now
                self.descs[key] = desc
                if item.exclusive:
                    self.exclusive.add(key)
                self._submit(key, desc)
            self.waiters.setdefault(key, []).append(None)

    def run(self) -> None:
        """Run until every request (and every request its callbacks make) is answered."""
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


def run_plans(
    plans: list[Plan],
    *,
    out: str | Path = "results",
    executor: cf.Executor | None = None,
    jobs: int | None = None,
    scheduler: str | None = None,
    progress: bool = False,
    retry_errors: bool = False,
    window: int | None = None,
    fingerprint: str | None = None,
) -> tuple[dict[str, StudyTable], RunStats]:
    """The run session: ``plans`` run together, their cases in ``out/cases.sqlite``;
    returns ``({study: StudyTable}, stats)``.  ``executor`` (any
    :class:`concurrent.futures.Executor`) wins over ``jobs`` and ``scheduler``; with it,
    ``window`` bounds the cases submitted at once (None: no bound; an executor that runs
    cases at ``submit`` needs 1 for the store to see each case as it finishes)."""
    from tqdm.auto import tqdm

    names = [p.name for p in plans]
    if len(set(names)) != len(names):
        raise ValueError(f"studies {names!r}: each study may be named once")
    t0 = time.perf_counter()
    with Store(Path(out)) as store:
        if retry_errors:
            store.forget_errors()
        run_ids = {p.name: store.begin_run(p.name, p.resolved()) for p in plans}
        if executor is not None:
            ctx = contextlib.nullcontext((executor, type(executor).__name__, window))
        else:
            ctx = make_executor(jobs, scheduler)
        status = "failed"
        try:
            with ctx as (ex, label, win):
                tqdm.monitor_interval = 0  # no monitor thread: workers may be forked later
                total = sum(p.estimate() for p in plans)
                bar = tqdm(total=total, disable=not progress, unit="case", desc="cases")
                drv = Driver(ex, store, bar, win)
                drv.stats.fingerprint = fingerprint or code_fingerprint()
                for p in plans:
                    p.start(drv)
                drv.run()
                bar.close()
                tables = {p.name: p.table(store) for p in plans}
            stats = drv.stats
            stats.executor = label
            status = "done"
        finally:
            for run_id in run_ids.values():
                store.end_run(run_id, time.perf_counter() - t0, status)
    stats.wall_s = time.perf_counter() - t0
    stats.store = str(store.path)
    return tables, stats
