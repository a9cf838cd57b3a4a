"""The recoverable-state atlas: kernel rays and every controller's reach on the same rays.

An atlas study (``studies/atlas/<name>.toml``) plans rays in two slices of the state
space (:func:`lab.analysis.kernel.slice_basis`): ``push`` (joint rates from upright
posture) and ``lean`` (ankle angle and rate, the hip straight at rest), ``rays`` rays
each, evenly spaced over the full circle.  On each ray it runs, as cases of the
engine's store and executors (so a killed run resumes, and the process pool and Dask
work as for every study):

* a ``kernel_ray`` case: :func:`lab.analysis.kernel.kernel_ray` along the ray, whose
  ``scale`` is the kernel's extent ``s_K``;
* for each controller, trials from the start states ``f s_K d`` (kind ``trial`` with an
  initial state ``x0`` and no disturbance), ``f`` searched by
  :class:`lab.engine.search.Search` on ``[0, high_frac]`` to ``resolution_frac`` (the
  "impulse" of the search is the fraction of the kernel here).

The table has one row per (slice, ray, controller), ``scale = f s_K``; the kernel's own
rows carry ``controller = "kernel"``.  The coverage of a controller in a slice is the
polar area ``1/2 int s^2 dtheta`` of its region over the kernel's, in the slice's scaled
coordinates (trapezoidal on the evenly spaced rays, i.e. the mean of ``s^2`` over the
rays divided by the kernel's mean of ``s^2``).  Reading a region as ``{s d: s <= s(theta)}``
assumes it is star-shaped from rest along each ray: the search's coarse probes check
that survival is monotone along the ray (``monotone``).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from lab.core.models import make_model
from lab.core.paper import ROOT
from lab.engine import study as S
from lab.engine.cases import code_fingerprint
from lab.engine.executors import make_executor
from lab.engine.search import Search
from lab.engine.store import Store

ATLAS_DIR = ROOT / "studies" / "atlas"
SLICES = ("push", "lean")
TABLE_COLUMNS = (
    "slice",
    "angle_rad",
    "controller",
    "scale",
    "kernel_scale",
    "fraction_of_kernel",
)


@dataclass(frozen=True)
class AtlasSpec:
    """An atlas study, as its TOML file declares it (see ``studies/atlas/atlas.toml``)."""

    name: str
    title: str
    description: str
    model: dict
    slices: tuple[str, ...]
    rays: int
    kernel: dict
    search: S.SearchSpec
    simulation: dict
    failure: dict
    controllers: tuple[str, ...]
    file: str = ""
    resolved: dict = field(default_factory=dict, repr=False)

    @property
    def foot(self) -> tuple[float, float]:
        return tuple(self.failure["foot_m"])

    @property
    def chain(self) -> bool:
        """``[kernel] chain`` (default true): one case per slice solves its rays in
        order, each warm-started from its neighbour (:func:`lab.analysis.kernel.kernel_rays`);
        false: one independent, cold case per ray."""
        return bool(self.kernel.get("chain", True))

    @property
    def kernel_params(self) -> dict:
        """The ``[kernel]`` keys that are :func:`lab.analysis.kernel.kernel_ray` keywords."""
        return {k: v for k, v in self.kernel.items() if k != "chain"}


def available() -> list[str]:
    """Names of the shipped atlas studies (``studies/atlas/*.toml``)."""
    return sorted(p.stem for p in ATLAS_DIR.glob("*.toml"))


def is_atlas(name_or_path) -> bool:
    """True for a shipped atlas name or a TOML file with ``[study] kind = "atlas"``."""
    p = Path(str(name_or_path))
    if p.suffix == ".toml" and p.exists():
        with open(p, "rb") as f:
            return tomllib.load(f).get("study", {}).get("kind") == "atlas"
    return str(name_or_path) in available()


def load(name_or_path) -> AtlasSpec:
    """Load and check an atlas study; a ValueError names the key, the value and what is
    allowed."""
    p = Path(str(name_or_path))
    if not (p.suffix == ".toml" and p.exists()):
        p = ATLAS_DIR / f"{name_or_path}.toml"
        if not p.exists():
            raise ValueError(
                f"atlas study {str(name_or_path)!r} is not defined; available: "
                f"{', '.join(available())}"
            )
    with open(p, "rb") as f:
        try:
            data = tomllib.load(f)
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"{p}: not valid TOML: {err}") from None
    st = data.get("study", {})
    if st.get("kind") != "atlas":
        raise ValueError(f"{p}: [study] kind = {st.get('kind')!r} is not allowed: use 'atlas'")
    a = data.get("atlas", {})
    slices = tuple(a.get("slices", SLICES))
    bad = [s for s in slices if s not in SLICES]
    if bad or not slices:
        raise ValueError(f"{p}: [atlas] slices = {list(slices)!r}: choose from {SLICES}")
    rays = a.get("rays", 36)
    if not isinstance(rays, int) or rays < 4:
        raise ValueError(f"{p}: [atlas] rays = {rays!r} is not allowed: an integer >= 4")
    kernel = dict(data.get("kernel", {}))
    sr = data.get("search", {})
    search = S.SearchSpec(
        low_Ns=0.0,
        high_Ns=float(sr.get("high_frac", 1.25)),
        resolution_Ns=float(sr.get("resolution_frac", 0.01)),
        probes=int(sr.get("probes", 6)),
    )
    if not 0 < search.resolution_Ns < search.high_Ns:
        raise ValueError(
            f"{p}: [search] resolution_frac = {search.resolution_Ns!r} is not allowed: it "
            f"must lie in (0, high_frac = {search.high_Ns!r})"
        )
    sim = {"t_final_s": 5.0, "dt_s": 1e-4, "record_dt_s": 1e-3, **data.get("simulation", {})}
    from lab.core.failure import FailureCriteria

    failure = FailureCriteria(**{**data.get("failure", {})}).as_dict()
    failure["foot_m"] = list(failure["foot_m"])
    ctrls = tuple(c["name"] for c in data.get("controller", []))
    if not ctrls:
        raise ValueError(f"{p}: no [[controller]] entries: name at least one")
    import controllers

    unknown = [c for c in ctrls if c not in controllers.available()]
    if unknown:
        raise ValueError(
            f"{p}: controller {unknown[0]!r} is not registered; "
            f"available: {', '.join(controllers.available())}"
        )
    model = data.get("model", {"builder": "double_pendulum"})
    model = {"builder": model.get("builder", "double_pendulum"), "params": model.get("params", {})}
    return AtlasSpec(
        name=st.get("name", p.stem),
        title=st.get("title", p.stem),
        description=st.get("description", ""),
        model=model,
        slices=slices,
        rays=rays,
        kernel=kernel,
        search=search,
        simulation=sim,
        failure=failure,
        controllers=ctrls,
        file=str(p),
        resolved=data,
    )


def _model(spec: AtlasSpec):
    return make_model(spec.model["builder"], spec.model["params"])


def kernel_desc(spec: AtlasSpec, direction, fingerprint: str) -> dict:
    return {
        "kind": "kernel_ray",
        "model": spec.model,
        "direction": [float(x) for x in direction],
        "failure": spec.failure,
        "params": spec.kernel_params,
        "code": fingerprint,
    }


def kernel_chain_desc(spec: AtlasSpec, directions, fingerprint: str) -> dict:
    """One case for a slice's rays in order (kind ``python``: this module's :func:`run`)."""
    return {
        "kind": "python",
        "module": __name__,
        "study": {
            "model": spec.model,
            "directions": [[float(x) for x in d] for d in directions],
            "failure": spec.failure,
            "params": spec.kernel_params,
        },
        "variant": {},
        "trajectory_dt_s": None,
        "code": fingerprint,
    }


def run(study: dict) -> dict:
    """The worker side of :func:`kernel_chain_desc`: the kernel along every direction,
    each ray warm-started from its neighbour (:func:`lab.analysis.kernel.kernel_rays`)."""
    from lab.analysis.kernel import kernel_rays
    from lab.core.failure import FailureCriteria

    f = dict(study["failure"])
    f["foot_m"] = tuple(f["foot_m"])
    model = make_model(study["model"]["builder"], study["model"]["params"])
    res = kernel_rays(
        model,
        study["directions"],
        foot=f["foot_m"],
        criteria=FailureCriteria(**f),
        **study["params"],
    )
    return {
        "summary": {
            "kernel_scale": [float(r.scale) for r in res],
            "kernel_success": [bool(r.success) for r in res],
            "kernel_status": [str(r.status) for r in res],
            "kernel_wall_s": [float(r.wall_time_s) for r in res],
            "kernel_iterations": [int(r.iterations) for r in res],
            "max_scaled_violation": [float(r.max_scaled_violation) for r in res],
        }
    }


def trial_desc(spec: AtlasSpec, controller: str, x0, fingerprint: str) -> dict:
    """A trial from the start state ``x0`` with no disturbance (:mod:`lab.engine.cases`)."""
    return {
        "kind": "trial",
        "model": spec.model,
        "controller": {"name": controller, "params": {}},
        "simulation": spec.simulation,
        "failure": spec.failure,
        "trajectory_dt_s": None,
        "disturbance": None,
        "x0": [float(x) for x in x0],
        "code": fingerprint,
    }


class _Who:
    """What the store's link needs of a controller spec."""

    def __init__(self, name: str):
        self.name, self.variant = name, "default"


def coverage(table: pd.DataFrame) -> pd.DataFrame:
    """Per slice and controller: ``1/2 int s^2 dtheta`` of its region over the kernel's
    (evenly spaced rays: the ratio of the means of ``s^2``); NaN rays are left out of
    both."""
    rows = []
    for sl, part in table.groupby("slice", sort=False):
        for ctrl, g in part.groupby("controller", sort=False):
            ok = g["scale"].notna() & g["kernel_scale"].notna()
            num = float((g.loc[ok, "scale"] ** 2).sum())
            den = float((g.loc[ok, "kernel_scale"] ** 2).sum())
            rows.append(
                {
                    "slice": sl,
                    "controller": ctrl,
                    "coverage": num / den if den > 0 else math.nan,
                    "rays": int(ok.sum()),
                }
            )
    return pd.DataFrame(rows)


def run_atlas(
    spec: AtlasSpec | str | Path,
    *,
    out: str | Path = "results",
    jobs: int | None = None,
    scheduler: str | None = None,
    executor=None,
    window: int | None = None,
    progress: bool = False,
    retry_errors: bool = False,
):
    """Run an atlas study on the engine (cases in ``out/cases.sqlite``); return
    ``(table, coverage, stats)``.  No file is written but the store."""
    import contextlib
    import time

    from lab.analysis.kernel import ray_angles, slice_direction
    from lab.engine.runner import RunStats, _Driver

    if not isinstance(spec, AtlasSpec):
        spec = load(spec)
    model = _model(spec)
    fp = code_fingerprint()
    out = Path(out)
    t0 = time.perf_counter()
    rows: list[dict] = []
    with Store(out) as store:
        if retry_errors:
            store.forget_errors()
        run_id = store.begin_run(spec.name, spec.resolved)
        if executor is not None:
            ctx = contextlib.nullcontext((executor, type(executor).__name__, window))
        else:
            ctx = make_executor(jobs, scheduler)
        status = "failed"
        try:
            with ctx as (ex, label, win):
                from tqdm.auto import tqdm

                tqdm.monitor_interval = 0
                bar = tqdm(disable=not progress, unit="case", desc="atlas")
                drv = _Driver(ex, store, bar, win)
                drv.stats = RunStats(fingerprint=fp)
                for sl in spec.slices:
                    angles = [float(a) for a in ray_angles(spec.rays)]
                    dirs = [slice_direction(model, sl, a, spec.foot) for a in angles]
                    if spec.chain:
                        _plan_chain(drv, spec, sl, angles, dirs, fp, rows)
                        continue
                    for angle, d in zip(angles, dirs):
                        _plan_ray(drv, spec, sl, angle, d, fp, rows)
                drv.run()
                bar.close()
                stats = drv.stats
            stats.executor = label
            status = "done"
        finally:
            store.end_run(run_id, time.perf_counter() - t0, status)
    stats.wall_s = time.perf_counter() - t0
    stats.store = str(store.path)
    table = pd.DataFrame([{k: r[k] for k in (*TABLE_COLUMNS, *_EXTRA)} for r in rows])
    table = table.sort_values(["slice", "angle_rad", "controller"], kind="stable")
    table = table.reset_index(drop=True)
    return table, coverage(table[table["controller"] != "kernel"]), stats


_EXTRA = ("outcome", "monotone", "cases_run", "error")


def _kernel_row(sl, angle) -> dict:
    return {
        "slice": sl,
        "angle_rad": angle,
        "controller": "kernel",
        "scale": math.nan,
        "kernel_scale": math.nan,
        "fraction_of_kernel": 1.0,
        "outcome": "",
        "monotone": True,
        "cases_run": 1,
        "error": "",
    }


def _on_kernel(drv, spec, krow, d, fp, rows, status, result, error) -> None:
    """A ray's kernel is known (or failed): its row, then its controllers' searches."""
    if status != "ok" or not result["kernel_success"]:
        krow["error"] = error or result["kernel_status"]
    if status != "ok":
        return
    s_k = float(result["kernel_scale"])
    krow["scale"] = krow["kernel_scale"] = s_k
    for c in spec.controllers:
        row = dict(krow, controller=c, error="")
        rows.append(row)
        _advance(drv, spec, c, Search(spec.search), row, d, s_k, fp)


def _plan_ray(drv, spec, sl, angle, d, fp, rows) -> None:
    krow = _kernel_row(sl, angle)
    rows.append(krow)

    def on_kernel(rec):
        _on_kernel(drv, spec, krow, d, fp, rows, rec["status"], rec["result"], rec.get("error"))

    drv.request(kernel_desc(spec, d, fp), on_kernel, spec.name, "kernel", None, (0,))


def _plan_chain(drv, spec, sl, angles, dirs, fp, rows) -> None:
    krows = [_kernel_row(sl, a) for a in angles]
    rows.extend(krows)

    def on_chain(rec):
        res = rec["result"]
        for i, (krow, d) in enumerate(zip(krows, dirs)):
            one = None if res is None else {k: v[i] for k, v in res.items()}
            _on_kernel(drv, spec, krow, d, fp, rows, rec["status"], one, rec.get("error"))

    drv.request(kernel_chain_desc(spec, dirs, fp), on_chain, spec.name, "kernel", None, (0,))


def _advance(drv, spec, c, search: Search, row, d, s_k, fp) -> None:
    asked = row.setdefault("_asked", set())
    for k in search.wanted():
        if k in asked:
            continue
        asked.add(k)
        x0 = search.value(k) * s_k * np.asarray(d)

        def on_probe(rec, k=k):
            if k in search.results:
                return
            ok = rec["status"] == "ok" and bool(rec["result"]["survived"])
            err = None if rec["status"] == "ok" else (rec.get("error") or "error")
            search.feed(k, ok, err)
            if search.done:
                summ = search.summary()
                f = summ["max_impulse_Ns"]
                row.update(
                    fraction_of_kernel=f,
                    scale=f * s_k,
                    outcome=summ["outcome"],
                    monotone=summ["monotone"],
                    cases_run=summ["cases_run"],
                )
            else:
                _advance(drv, spec, c, search, row, d, s_k, fp)

        drv.request(trial_desc(spec, c, x0, fp), on_probe, spec.name, "probe", _Who(c), (1,))
