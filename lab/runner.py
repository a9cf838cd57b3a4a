"""The study runner: cases, executors, bisection, progress, tables.

A study (:mod:`lab.study`) becomes *cases*: plain-dict descriptions of one trial (or
one bound computation), each keyed by the hash of its canonical JSON
(:func:`lab.store.case_key`).  Cases go to any :class:`concurrent.futures.Executor`
as descriptions, never as models or controllers (CasADi objects do not pickle);
each worker process builds the model and the controller from the description,
once per process (:func:`run_case` and its module-level caches).  The driving
process stores every result as it arrives (:class:`lab.store.Store`), so a killed
run resumes without redoing finished cases, and builds the tidy tables from the
stored results only, so a resumed, a repeated and a distributed run give the same
table.

Largest survivable impulse (``[search]``): probes on an evenly spaced grid in
``[low_Ns, high_Ns]`` first, then bisection between the last surviving probe and
the first failing one, on the grid of multiples of ``resolution_Ns``.  This
**assumes survival is monotone in the impulse between the bracket's ends**; the
coarse probes check it cheaply, and a row whose probes are not monotone (a
survival above a failure) says so (``monotone = False``, ``non_monotone_Ns``).  The
result is then the edge below the *first* failure, the conservative reading.  A
probe that errors counts as a failure and is reported in ``probe_errors``.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import hashlib
import heapq
import math
import os
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from lab import study as S
from lab.store import Store, canonical_json, case_key

ROOT = Path(__file__).resolve().parent.parent

# The hash of every source that can change a result is part of every case
# description, so a store never serves results computed by other code: all of
# lab/ and controllers/ except the modules that only read, write or show results.
FINGERPRINT_SOURCES = ("lab/*.py", "controllers/*.py")
FINGERPRINT_EXCLUDE = frozenset(
    {
        "lab/__main__.py",
        "lab/bench.py",
        "lab/cli.py",
        "lab/export.py",
        "lab/plots.py",
        "lab/store.py",
        "lab/study.py",
    }
)
FINGERPRINT_PACKAGES = ("casadi", "numpy", "scipy", "control", "cvxpy", "osqp", "clarabel")

# Measured wall times reported by sampled controllers: they differ from run to run,
# so they are the only columns outside the bit-for-bit reproducibility guarantee.
TIMING_COLUMNS = ("solve_us_p50", "solve_us_p95", "solve_us_max")


def package_versions(names: Iterable[str]) -> dict[str, str | None]:
    from importlib import metadata

    out = {}
    for n in names:
        try:
            out[n] = metadata.version(n)
        except metadata.PackageNotFoundError:
            out[n] = None
    return out


def code_fingerprint() -> str:
    """SHA-256 (first 16 hex digits) of the physics sources and package versions."""
    h = hashlib.sha256()
    for pattern in FINGERPRINT_SOURCES:
        for p in sorted(ROOT.glob(pattern)):
            if p.relative_to(ROOT).as_posix() in FINGERPRINT_EXCLUDE:
                continue
            h.update(p.relative_to(ROOT).as_posix().encode())
            h.update(p.read_bytes())
    h.update(canonical_json(package_versions(FINGERPRINT_PACKAGES)).encode())
    return h.hexdigest()[:16]


# --- worker side -------------------------------------------------------------------

_LOCK = threading.Lock()  # one case at a time per process: CasADi Functions hold work memory
_MODELS: dict[str, object] = {}
_CONTROLLERS: dict[str, object] = {}


def _model(desc: dict):
    key = case_key(desc)
    if key not in _MODELS:
        from lab.models import double_pendulum, planar_biped

        build = {"double_pendulum": double_pendulum, "planar_biped": planar_biped}
        _MODELS[key] = build[desc["builder"]](**desc["params"])
    return _MODELS[key]


def _plant(model_desc: dict, plant: dict | None):
    """The simulated plant: the model itself, or its perturbed copy (model mismatch)."""
    if not plant:
        return _model(model_desc)
    key = case_key({"model": model_desc, "plant": plant})
    if key not in _MODELS:
        from lab.imperfections import perturbed
        from lab.models import build_model

        _MODELS[key] = build_model(perturbed(_model(model_desc).params, **plant))
    return _MODELS[key]


def _controller(model_desc: dict, ctrl_desc: dict):
    """The controller of a case.  Continuous controllers are built once per process
    and description (their compiled rollout is cached on the object).  Sampled ones
    keep solver state between calls (warm starts), so each case gets a fresh one:
    a case's result then cannot depend on which cases ran before it on that worker."""
    import controllers

    model = _model(model_desc)
    key = case_key({"model": model_desc, "controller": ctrl_desc})
    ctrl = _CONTROLLERS.get(key)
    if ctrl is None:
        ctrl = controllers.make(ctrl_desc["name"], model, **ctrl_desc["params"])
        if getattr(ctrl, "kind", None) == "continuous":
            _CONTROLLERS[key] = ctrl
    return model, ctrl


def _disturbance(d: dict):
    from lab.disturbances import Impulse, Push

    if d["kind"] == "impulse":
        return Impulse(d["impulse_Ns"], link=d["link"], at=d["at_frac"], t=d["t_s"])
    return Push(d["force_N"], d["duration_s"], link=d["link"], at=d["at_frac"], t=d["t_s"])


def _run_trial(desc: dict) -> tuple[dict, bytes | None]:
    from lab.failure import FailureCriteria
    from lab.imperfections import Actuation, Sensing
    from lab.metrics import trajectory_metrics
    from lab.simulate import simulate
    from lab.store import frame_to_bytes

    model, ctrl = _controller(desc["model"], desc["controller"])
    f = dict(desc["failure"])
    f["foot_m"] = tuple(f["foot_m"])
    criteria = FailureCriteria(**f)
    sim = desc["simulation"]
    traj = simulate(
        _plant(desc["model"], desc.get("plant")),  # the controller keeps the nominal model
        ctrl,
        _disturbance(desc["disturbance"]),
        t_final=sim["t_final_s"],
        dt=sim["dt_s"],
        record_dt=sim["record_dt_s"],
        criteria=criteria,
        sensing=Sensing(**desc.get("sensing", {})),
        actuation=Actuation(**desc.get("actuation", {})),
        stop_on_failure=True,  # the metrics stop at the failure anyway
    )
    period = getattr(ctrl, "period_s", None) if ctrl.kind == "sampled" else None
    metrics = trajectory_metrics(traj, criteria, period)
    blob = None
    if desc.get("trajectory_dt_s"):
        every = max(1, int(round(desc["trajectory_dt_s"] / traj.meta["record_dt"])))
        blob = frame_to_bytes(traj.to_frame(every=every))
    return metrics, blob


def _run_bound(desc: dict) -> tuple[dict, None]:
    import lab

    fn = getattr(lab, "recoverability_bound", None)
    if fn is None:
        from lab.bound import recoverability_bound as fn
    from lab.failure import FailureCriteria

    model = _model(desc["model"])
    p = desc["disturbance_point"]
    f = dict(desc["failure"])
    f["foot_m"] = tuple(f["foot_m"])
    res = fn(
        model,
        disturbance_point=(p["link"], p["at_frac"]),
        foot=f["foot_m"],
        criteria=FailureCriteria(**f),
        **desc["params"],
    )
    return {
        "bound_Ns": float(res.impulse_Ns),
        "bound_success": bool(getattr(res, "success", True)),
        "bound_status": str(getattr(res, "status", "")),
    }, None


def run_case(desc: dict) -> dict:
    """Run one case from its description (in a worker).  Never raises: an exception
    or a non-finite state becomes ``status = "error"`` with the error text."""
    import traceback

    t0 = time.perf_counter()
    rec = {"key": case_key(desc), "worker": f"{socket.gethostname()}:{os.getpid()}"}
    try:
        with _LOCK:
            if desc["kind"] == "trial":
                result, blob = _run_trial(desc)
            elif desc["kind"] == "bound":
                result, blob = _run_bound(desc)
            else:
                raise ValueError(f"case kind {desc['kind']!r} is unknown")
        rec.update(status="ok", result=result, trajectory=blob, error=None)
    except Exception as err:  # noqa: BLE001 - recorded, the study goes on
        tb = traceback.format_exc(limit=4)
        rec.update(
            status="error", result=None, trajectory=None, error=f"{type(err).__name__}: {err}\n{tb}"
        )
    rec["wall_s"] = time.perf_counter() - t0
    return rec


# --- executors ---------------------------------------------------------------------


class SerialExecutor(cf.Executor):
    """Runs each call at ``submit`` in this process (``--jobs 1``)."""

    def submit(self, fn, /, *args, **kwargs):
        fut: cf.Future = cf.Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as err:  # noqa: BLE001
            fut.set_exception(err)
        return fut


def default_jobs() -> int:
    return os.cpu_count() or 1


@contextlib.contextmanager
def make_executor(jobs: int | None = None, scheduler: str | None = None):
    """Yield ``(executor, description, window)``: a Dask cluster's executor if
    ``scheduler`` is given, else in-process for ``jobs == 1``, else a process pool of
    ``jobs`` workers (default: the number of cores).  ``window`` is how many cases the
    driver keeps submitted at once (see :class:`_Driver`)."""
    if scheduler:
        try:
            from dask.distributed import Client
        except ImportError:
            raise ValueError(
                "--scheduler needs dask.distributed, which is not installed: "
                "pip install 'balance-lab[distributed]'"
            ) from None
        client = Client(scheduler)
        try:
            threads = client.nthreads()  # {worker address: threads}
            label = f"dask.distributed at {scheduler} ({len(threads)} workers)"
            yield client.get_executor(pure=False), label, max(4, 2 * sum(threads.values()))
        finally:
            client.close()
        return
    jobs = default_jobs() if jobs is None else int(jobs)
    if jobs < 1:
        raise ValueError(f"jobs = {jobs!r} is not allowed: it must be >= 1")
    if jobs == 1:
        yield SerialExecutor(), "in-process (jobs = 1)", 1
        return
    method, ctx = _mp_context()
    with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as ex:
        # Start every worker now, before the driver starts any thread (progress bar).
        for f in [ex.submit(_ready) for _ in range(jobs)]:
            f.result()
        yield ex, f"process pool ({jobs} workers, {method})", jobs + 1


def _ready() -> int:
    return os.getpid()


def _mp_context():
    """Worker processes by ``fork`` where the platform has it (Linux): the workers
    inherit the imported lab, and a script calling :func:`run_study` needs no
    ``if __name__ == "__main__"`` guard.  Elsewhere ``spawn`` (macOS, Windows), where
    a script needs that guard, as with any process pool.  No worker touches the
    parent's SQLite connection (only the driver writes the store)."""
    import multiprocessing

    if "fork" in multiprocessing.get_all_start_methods() and sys.platform != "darwin":
        return "fork", multiprocessing.get_context("fork")
    return "spawn", multiprocessing.get_context("spawn")


# --- bisection ---------------------------------------------------------------------


@dataclass
class Search:
    """Largest survivable impulse on the grid ``low + k * resolution`` (k integer):
    coarse probes, then bisection (see the module docstring for the assumption)."""

    spec: S.SearchSpec
    results: dict[int, bool] = field(default_factory=dict)
    errors: dict[int, str] = field(default_factory=dict)
    lo: int | None = None
    hi: int | None = None
    done: bool = False
    outcome: str = ""

    def __post_init__(self) -> None:
        s = self.spec
        self.k0 = round(s.low_Ns / s.resolution_Ns)
        self.n = round((s.high_Ns - s.low_Ns) / s.resolution_Ns)
        self.probes = sorted({round(i * self.n / (s.probes - 1)) for i in range(s.probes)})

    def value(self, k: int) -> float:
        """[N s] the impulse at grid index ``k``."""
        return round((self.k0 + k) * self.spec.resolution_Ns, 10)

    def wanted(self) -> list[int]:
        """Grid indices whose outcome the search needs now and does not know."""
        if self.done:
            return []
        if self.lo is None and self.hi is None:
            missing = [k for k in self.probes if k not in self.results]
            if missing:
                return missing
            self._bracket()
            if self.done:
                return []
        mid = (self.lo + self.hi) // 2
        while mid in self.results and not self.done:  # known already: apply it
            self.lo, self.hi = (mid, self.hi) if self.results[mid] else (self.lo, mid)
            self._check_done()
            mid = (self.lo + self.hi) // 2
        return [] if self.done else [mid]

    def _bracket(self) -> None:
        fails = [k for k in self.probes if not self.results[k]]
        if not fails:
            self.lo, self.hi, self.done = self.probes[-1], None, True
            self.outcome = "survived the whole bracket (max_impulse_Ns is a lower bound)"
            return
        f = fails[0]
        if f == self.probes[0]:
            self.lo, self.hi, self.done = None, f, True
            self.outcome = "failed at the bracket's low end"
            return
        self.lo, self.hi = self.probes[self.probes.index(f) - 1], f
        self._check_done()

    def _check_done(self) -> None:
        if self.hi - self.lo <= 1:
            self.done = True
            self.outcome = "bracketed"

    def feed(self, k: int, survived: bool, error: str | None = None) -> None:
        self.results[k] = bool(survived)
        if error:
            self.errors[k] = error
        if self.lo is not None and self.hi is not None and not self.done:
            if self.lo < k < self.hi:
                if survived:
                    self.lo = k
                else:
                    self.hi = k
                self._check_done()

    @property
    def non_monotone(self) -> list[int]:
        """Probe indices that survived above a failing probe."""
        first_fail = next((k for k in self.probes if not self.results.get(k, True)), None)
        if first_fail is None:
            return []
        return [k for k in self.probes if k > first_fail and self.results.get(k)]

    def estimate(self) -> int:
        """Cases this search will need in all (for the progress bar)."""
        step = self.n / max(1, len(self.probes) - 1)
        return len(self.probes) + max(0, math.ceil(math.log2(max(step, 1.0))))

    def summary(self) -> dict:
        s = self.spec
        nm = self.non_monotone
        return {
            "max_impulse_Ns": self.value(self.lo) if self.lo is not None else math.nan,
            "first_failure_Ns": self.value(self.hi) if self.hi is not None else math.nan,
            "resolution_Ns": s.resolution_Ns,
            "low_Ns": s.low_Ns,
            "high_Ns": s.high_Ns,
            "outcome": self.outcome,
            "monotone": not nm,
            "non_monotone_Ns": " ".join(f"{self.value(k):g}" for k in nm),
            "cases_run": len(self.results),
            "probe_errors": len(self.errors),
        }


def bisect(spec: S.SearchSpec, survives: Callable[[float], bool]) -> Search:
    """Run a :class:`Search` against a plain function (serially); for tests and for
    searches over something other than the simulator."""
    s = Search(spec)
    while not s.done:
        wanted = s.wanted()
        if not wanted and not s.done:
            raise RuntimeError(f"search stalled: {s.summary()}")
        for k in wanted:
            s.feed(k, survives(s.value(k)))
    return s


# --- plans: what a study asks for -----------------------------------------------------


def model_label(spec: S.ModelSpec) -> str:
    p = S.params_dict(spec.params)
    if not p:
        return spec.builder
    return f"{spec.builder}({','.join(f'{k}={v}' for k, v in p.items())})"


def _base_desc(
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
        },
        "failure": S.params_dict(study.failure),
        "trajectory_dt_s": study.output.trajectory_dt_s if study.output.trajectories else None,
        "code": fingerprint,
    }
    # Only non-empty imperfections enter the description: an ideal entry is then the
    # very same case as in an ideal study (same key, same stored result).
    if imp is not None:
        for part in ("sensing", "actuation", "plant"):
            if getattr(imp, part):
                desc[part] = S.params_dict(getattr(imp, part))
    return desc


def _dist_desc(study: S.Study, link=None, at_frac=None, **magnitude) -> dict:
    d = study.disturbance
    return {
        "kind": d.kind,
        "link": d.link if link is None else link,
        "at_frac": d.at_frac if at_frac is None else at_frac,
        "t_s": d.t_s,
        **magnitude,
    }


def grid_disturbances(study: S.Study) -> list[dict]:
    """Every grid case: each push point, each direction, each magnitude."""
    d = study.disturbance
    out = []
    for link, at in d.where():
        for sign in d.directions:
            if d.kind == "impulse":
                out += [_dist_desc(study, link, at, impulse_Ns=sign * x) for x in d.impulse_Ns]
            else:
                out += [
                    _dist_desc(study, link, at, force_N=sign * f, duration_s=t)
                    for f in d.force_N
                    for t in d.duration_s
                ]
    return out


def bound_available() -> tuple[bool, str]:
    """(True, "") if ``lab.recoverability_bound`` can be imported, else (False, why)."""
    import importlib.util

    import lab

    if hasattr(lab, "recoverability_bound"):
        return True, ""
    try:
        spec = importlib.util.find_spec("lab.bound")
    except ImportError as err:
        return False, str(err)
    if spec is None:
        return False, "lab.bound does not exist yet"
    try:
        mod = importlib.import_module("lab.bound")
    except Exception as err:  # noqa: BLE001 - another module's problem, reported
        return False, f"lab.bound does not import: {type(err).__name__}: {err}"
    if not hasattr(mod, "recoverability_bound"):
        return False, "lab.bound has no recoverability_bound"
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


@dataclass
class StudyRun:
    """The driver's bookkeeping for one study."""

    study: S.Study
    rows: list[dict] = field(default_factory=list)  # one per (controller, variant, disturbance)
    searches: list[tuple[S.ControllerSpec, Search, dict]] = field(default_factory=list)
    bound: dict | None = None
    notes: list[str] = field(default_factory=list)
    errors: int = 0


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


def _static_columns(
    study: S.Study, c: S.ControllerSpec, paper: dict, imp: S.ImperfectionSpec | None = None
) -> dict:
    value, note = S.paper_max_impulse(c.paper, paper)
    d = study.disturbance
    cols = {
        "study": study.name,
        "controller": c.name,
        "variant": c.variant,
        "model": model_label(study.model),
        "disturbance": d.kind,
        "push_link": d.link,
        "push_at_frac": d.at_frac,
        "push_time_s": d.t_s,
        "_paper": (value, note),
    }
    if imp is not None:
        cols["imperfection"] = imp.name
        cols["seed"] = math.nan if imp.seed is None else imp.seed
        if imp.sensing or imp.actuation or imp.plant:
            # the paper's numbers are for the ideal case only
            cols["_paper"] = (math.nan, "the paper has no imperfect case")
    return cols


def _metric_columns(rec: dict | None) -> dict:
    if rec is None:
        return {}
    if rec["status"] != "ok":
        return {"survived": False, "error": (rec.get("error") or "").splitlines()[0]}
    return {**rec["result"], "error": ""}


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
    paper = S.paper_data()
    kinds = {}
    for st in studies:
        kinds.update({(st.name, *k): v for k, v in S.check_runnable(st).items()})
    has_bound, why_no_bound = bound_available()

    runs: list[StudyRun] = [StudyRun(st) for st in studies]
    estimate = 0
    for r in runs:
        st = r.study
        estimate += len(st.controllers) * max(1, len(st.imperfections)) * (
            len(grid_disturbances(st)) if st.search is None else Search(st.search).estimate()
        ) + int(st.bound.enabled and has_bound)
    tqdm.monitor_interval = 0  # no monitor thread: worker processes may be forked later
    bar = tqdm(total=estimate, disable=not progress, unit="case", desc="cases", leave=True)
    drv = _Driver(executor, store, bar, window)
    drv.stats.fingerprint = fingerprint

    for r in runs:
        st = r.study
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
            base = _base_desc(st, c, fingerprint, imp)
            static = _static_columns(st, c, paper, imp)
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
        tables[r.study.name] = _table(r)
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
        dist = _dist_desc(st, impulse_Ns=search.value(k))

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


def _table(r: StudyRun) -> pd.DataFrame:
    st = r.study
    bound_Ns = math.nan
    if r.bound is not None and r.bound.get("status") == "ok":
        res = r.bound["result"]
        bound_Ns = float(res["bound_Ns"])
        r.notes.append(
            f"bound_Ns: lab.recoverability_bound with the study's model, push point and "
            f"failure criteria (status {res.get('bound_status', '')!r})"
        )
        if not res.get("bound_success", True):
            r.notes.append("bound_Ns: the bound's solver did not report success; read with care")
    elif r.bound is not None and r.bound.get("status") == "error":
        first = (r.bound.get("error") or "").splitlines()[0]
        r.notes.append(f"bound_Ns is NaN: lab.recoverability_bound failed: {first}")
    records = []
    for row in r.rows:
        value, note = row["_paper"]
        out = {k: v for k, v in row.items() if not k.startswith("_")}
        if st.search is not None:
            search: Search = row["_search"]
            out.update(search.summary())
            at_max = row["_recs"].get(search.lo) if search.lo is not None else None
            at_fail = row["_recs"].get(search.hi) if search.hi is not None else None
            fail_metrics = _metric_columns(at_fail)
            out["first_failure"] = fail_metrics.get("failure", "")
            out["first_failure_time_s"] = fail_metrics.get("failure_time_s", math.nan)
            out["first_failure_detail"] = fail_metrics.get("failure_detail", "")
            errs = [e.splitlines()[0] for e in search.errors.values()]
            out["error"] = errs[0] if errs else ""
            out["paper_max_impulse_Ns"] = value
            out["paper_note"] = note
            out["diff_from_paper_Ns"] = out["max_impulse_Ns"] - value
            out["bound_Ns"] = bound_Ns
            out["fraction_of_bound"] = out["max_impulse_Ns"] / bound_Ns
            m = _metric_columns(at_max)
            for drop in ("survived", "failure", "failure_time_s", "failure_detail", "error"):
                m.pop(drop, None)
            out.update(m)
            out["case_key"] = at_max["key"] if at_max else ""
        else:
            rec = row["_rec"]
            out.update(
                {
                    "impulse_Ns": out.get("impulse_Ns", math.nan)
                    if st.disturbance.kind == "impulse"
                    else out["force_N"] * out["duration_s"],
                }
            )
            out.update(_metric_columns(rec))
            out["paper_max_impulse_Ns"] = value
            out["paper_note"] = note
            out["bound_Ns"] = bound_Ns
            out["fraction_of_bound"] = out["impulse_Ns"] / bound_Ns
            out["case_key"] = rec["key"] if rec else ""
            if rec is not None and rec["status"] != "ok":
                r.errors += 1
        records.append(out)
    df = pd.DataFrame.from_records(records)
    df = df[_column_order(df.columns)]
    df.attrs["notes"] = list(r.notes)
    df.attrs["study"] = st.name
    return df


_FIRST = [
    "study",
    "controller",
    "variant",
    "imperfection",
    "seed",
    "model",
    "disturbance",
    "push_link",
    "push_at_frac",
    "push_time_s",
    "impulse_Ns",
    "force_N",
    "duration_s",
    "max_impulse_Ns",
    "first_failure_Ns",
    "paper_max_impulse_Ns",
    "paper_note",
    "diff_from_paper_Ns",
    "bound_Ns",
    "fraction_of_bound",
    "survived",
    "failure",
    "failure_time_s",
    "failure_detail",
    "first_failure",
    "first_failure_time_s",
    "first_failure_detail",
    "resolution_Ns",
    "low_Ns",
    "high_Ns",
    "outcome",
    "monotone",
    "non_monotone_Ns",
    "cases_run",
    "probe_errors",
]


def _column_order(cols) -> list[str]:
    cols = list(cols)
    first = [c for c in _FIRST if c in cols]
    last = [c for c in ("error", "case_key") if c in cols]
    return first + [c for c in cols if c not in first and c not in last] + last


# --- the public face -----------------------------------------------------------------


def run_studies(
    studies: Iterable[str | Path | S.Study],
    *,
    out: str | Path = "results",
    executor: cf.Executor | None = None,
    jobs: int | None = None,
    scheduler: str | None = None,
    progress: bool = False,
    write: bool = True,
    latex: bool | None = None,
    retry_errors: bool = False,
    window: int | None = None,
) -> tuple[dict[str, pd.DataFrame], RunStats]:
    """Run several studies together; write their outputs under ``out/<study>/``.

    ``executor`` (any :class:`concurrent.futures.Executor`) wins over ``jobs`` and
    ``scheduler``; with it, ``window`` bounds the cases submitted at once (None: no
    bound; an executor that runs cases at ``submit`` needs 1 for the store to see
    each case as it finishes).  Returns ``({study: table}, stats)``."""
    studies = [s if isinstance(s, S.Study) else S.load(s) for s in studies]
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
        if write:
            from lab import export

            for s in studies:
                export.write_study(s, tables[s.name], out / s.name, stats, store, latex=latex)
    return tables, stats


def run_study(study: str | Path | S.Study, **kw) -> pd.DataFrame:
    """Run one study (a shipped name such as ``"paper-fig6"``, a TOML path, or a
    :class:`lab.study.Study`) and return its tidy table.  Keywords as
    :func:`run_studies` (``out``, ``executor``, ``jobs``, ``scheduler``, ``progress``,
    ``write``)."""
    tables, _ = run_studies([study], **kw)
    return next(iter(tables.values()))


def table_equal(a: pd.DataFrame, b: pd.DataFrame, ignore=TIMING_COLUMNS) -> bool:
    """Bit-for-bit equality of two study tables (NaN equals NaN), except ``ignore``."""
    cols_a = [c for c in a.columns if c not in ignore]
    cols_b = [c for c in b.columns if c not in ignore]
    return cols_a == cols_b and a[cols_a].equals(b[cols_b])
