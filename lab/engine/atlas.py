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

import numpy as np
import pandas as pd

from lab.core.models import make_model
from lab.engine.atlas_spec import (  # noqa: F401 - the atlas's file, read by the schema
    ATLAS_DIR,
    SLICES,
    AtlasSearchSpec,
    AtlasSpec,
    available,
    is_atlas,
    load,
)
from lab.engine.search import Search
from lab.engine.table import StudyTable

TABLE_COLUMNS = (
    "slice",
    "angle_rad",
    "controller",
    "scale",
    "kernel_scale",
    "fraction_of_kernel",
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
    """One case for a slice's rays in order, each warm-started from its neighbour
    (kind ``kernel_rays``: :func:`lab.analysis.kernel.kernel_rays` in a worker)."""
    return {
        "kind": "kernel_rays",
        "model": spec.model,
        "directions": [[float(x) for x in d] for d in directions],
        "failure": spec.failure,
        "params": spec.kernel_params,
        "code": fingerprint,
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


class AtlasPlan:
    """The plan of an atlas study (:class:`lab.engine.session.Plan`): per slice the
    kernel's rays (one chained case, or one case per ray), and once a ray's kernel is
    known, each controller's search along it."""

    def __init__(self, spec: AtlasSpec, fingerprint: str):
        self.study, self.name, self.fp = spec, spec.name, fingerprint
        self.rows: list[dict] = []

    def resolved(self) -> dict:
        return self.study.resolved

    def estimate(self) -> int:
        spec = self.study
        kernels = len(spec.slices) * (1 if spec.chain else spec.rays)
        probes = len(spec.slices) * spec.rays * len(spec.controllers)
        return kernels + probes * Search(spec.search.bisection()).estimate()

    def start(self, drv) -> None:
        from lab.analysis.kernel import ray_angles, slice_direction

        spec = self.study
        model = _model(spec)
        for sl in spec.slices:
            angles = [float(a) for a in ray_angles(spec.rays)]
            dirs = [slice_direction(model, sl, a, spec.foot) for a in angles]
            if spec.chain:
                _plan_chain(drv, spec, sl, angles, dirs, self.fp, self.rows)
                continue
            for angle, d in zip(angles, dirs):
                _plan_ray(drv, spec, sl, angle, d, self.fp, self.rows)

    def table(self, store=None) -> StudyTable:
        """The atlas's table (one row per slice, ray and controller) and, in ``extra``,
        its ``coverage``."""
        table = pd.DataFrame([{k: r[k] for k in (*TABLE_COLUMNS, *_EXTRA)} for r in self.rows])
        table = table.sort_values(["slice", "angle_rad", "controller"], kind="stable")
        table = table.reset_index(drop=True)
        cover = coverage(table[table["controller"] != "kernel"])
        errors = int((table["error"] != "").sum())
        return StudyTable(table, [], [], errors, "atlas", {"coverage": cover})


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
        _advance(drv, spec, c, Search(spec.search.bisection()), set(), row, d, s_k, fp)


def _plan_ray(drv, spec, sl, angle, d, fp, rows) -> None:
    krow = _kernel_row(sl, angle)
    rows.append(krow)

    def on_kernel(rec):
        _on_kernel(drv, spec, krow, d, fp, rows, rec["status"], rec["result"], rec.get("error"))

    drv.request(kernel_desc(spec, d, fp), on_kernel, spec.name, "kernel", priority=(0,))


def _plan_chain(drv, spec, sl, angles, dirs, fp, rows) -> None:
    krows = [_kernel_row(sl, a) for a in angles]
    rows.extend(krows)

    def on_chain(rec):
        res = rec["result"]
        for i, (krow, d) in enumerate(zip(krows, dirs)):
            one = None if res is None else {k: v[i] for k, v in res.items()}
            _on_kernel(drv, spec, krow, d, fp, rows, rec["status"], one, rec.get("error"))

    drv.request(kernel_chain_desc(spec, dirs, fp), on_chain, spec.name, "kernel", priority=(0,))


def _advance(drv, spec, c, search: Search, asked: set[int], row, d, s_k, fp) -> None:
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
                _advance(drv, spec, c, search, asked, row, d, s_k, fp)

        desc = trial_desc(spec, c, x0, fp)
        drv.request(desc, on_probe, spec.name, "probe", (c, "default"), (1,))
