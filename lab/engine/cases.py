"""Cases: a case is a plain-dict description of one trial or one bound computation,
keyed by the hash of its canonical JSON (:func:`lab.engine.store.case_key`).

Cases go to any :class:`concurrent.futures.Executor` as descriptions, never as models
or controllers (CasADi objects do not pickle); each worker process builds the model
and the controller from the description, once per process (:func:`run_case` and its
module-level caches).  The code fingerprint (:func:`code_fingerprint`) is part of every
description, so a store never serves results computed by other code.
"""

from __future__ import annotations

import hashlib
import math
import os
import socket
import threading
import time
from collections.abc import Iterable

from lab.core.disturbances import from_description
from lab.core.paper import ROOT
from lab.engine.spec import CRITERIA
from lab.engine.store import canonical_json, case_key

# The hash of every source that can change a result is part of every case
# description, so a store never serves results computed by other code: the layers
# that compute (the physics core, the simulator, trajectory optimisation, analysis,
# the engine), the controllers and the Python studies.  The reports and the CLI only
# show results: editing a plot invalidates no stored case.
FINGERPRINT_SOURCES = (
    "lab/core/*.py",
    "lab/sim/*.py",
    "lab/trajopt/*.py",
    "lab/analysis/*.py",
    "lab/engine/*.py",
    "controllers/*.py",
    "studies/*.py",
)
FINGERPRINT_PACKAGES = ("casadi", "numpy", "scipy", "control", "cvxpy", "osqp", "clarabel")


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
        from lab.core.models import make_model

        _MODELS[key] = make_model(desc["builder"], desc["params"])
    return _MODELS[key]


def _plant(model_desc: dict, plant: dict | None):
    """The simulated plant: the model itself, or its perturbed copy (model mismatch)."""
    if not plant:
        return _model(model_desc)
    key = case_key({"model": model_desc, "plant": plant})
    if key not in _MODELS:
        from lab.core.models import build_model
        from lab.sim.imperfections import perturbed

        _MODELS[key] = build_model(perturbed(_model(model_desc).params, **plant))
    return _MODELS[key]


def _controller(model_desc: dict, ctrl_desc: dict, plugins: list[str] = ()):
    """The controller of a case.  Continuous controllers are built once per process
    and description (their compiled rollout is cached on the object).  Sampled ones
    keep solver state between calls (warm starts), so each case gets a fresh one:
    a case's result then cannot depend on which cases ran before it on that worker."""
    import controllers

    controllers.load_plugins(plugins)  # once per process; a fork inherits the driver's
    model = _model(model_desc)
    key = case_key({"model": model_desc, "controller": ctrl_desc})
    ctrl = _CONTROLLERS.get(key)
    if ctrl is None:
        ctrl = controllers.make(ctrl_desc["name"], model, **ctrl_desc["params"])
        if getattr(ctrl, "kind", None) == "continuous":
            _CONTROLLERS[key] = ctrl
    return model, ctrl


def _run_trial(desc: dict):
    from lab.core.failure import FailureCriteria
    from lab.sim.imperfections import Actuation, Sensing
    from lab.sim.metrics import trajectory_metrics
    from lab.sim.simulate import simulate

    model, ctrl = _controller(desc["model"], desc["controller"], desc.get("plugins", ()))
    criteria = FailureCriteria(**desc["failure"])
    sim = desc["simulation"]
    engine = sim.get("engine", "lab")
    # The lab's engine is simulate's default: its trials call simulate as they always
    # have; another engine gets its name and the case's contact.
    other = {} if engine == "lab" else {"engine": engine, "contact": _contact(desc)}
    traj = simulate(
        _plant(desc["model"], desc.get("plant")),  # the controller keeps the nominal model
        ctrl,
        None if desc["disturbance"] is None else from_description(desc["disturbance"]),
        t_final=sim["t_final_s"],
        dt=sim["dt_s"],
        record_dt=sim["record_dt_s"],
        criteria=criteria,
        sensing=Sensing(**desc.get("sensing", {})),
        actuation=Actuation(**desc.get("actuation", {})),
        # the metrics stop at the rule's failure anyway; a physics verdict needs the
        # whole trial (what the body and the foot did after the rule's failure)
        stop_on_failure=sim.get("criterion", "rule") == "rule",
        latency=desc.get("timing", {}).get("latency", "ideal"),
        x0=desc.get("x0"),  # a start state (the atlas); absent: upright rest
        **other,
    )
    period = getattr(ctrl, "period_s", None) if ctrl.kind == "sampled" else None
    metrics = trajectory_metrics(traj, criteria, period)
    return verdict(metrics, traj.meta, sim.get("criterion", "rule")), traj


# The contact quantities an engine with a foot body reports in its trajectory's meta,
# recorded with the case when present (absent for the lab's engine).
CONTACT_KEYS = ("first_roll_s", "max_foot_pitch_rad", "max_slip_m")


def verdict(metrics: dict, meta: dict, criterion: str = "rule") -> dict:
    """A trial's metrics with its verdict by ``criterion``: ``"rule"`` keeps the
    failure criteria's (the paper's foot rule, :mod:`lab.core.failure`); ``"physics"``
    takes the engine's own, ``meta["physics"] = {"failure": str | None,
    "failure_time": float | None, "detail": str}`` (a trial with no such verdict is
    an error).  The contact quantities of :data:`CONTACT_KEYS` in ``meta`` join the
    metrics (None: NaN, e.g. a foot that never rolled)."""
    if criterion not in CRITERIA:
        raise ValueError(
            f"criterion = {criterion!r} is not allowed: choose one of {', '.join(CRITERIA)}"
        )
    out = dict(metrics)
    if criterion == "physics":
        phys = meta.get("physics")
        if not isinstance(phys, dict) or "failure" not in phys:
            raise ValueError(
                f"criterion = 'physics', but the engine {meta.get('engine', 'lab')!r} gave "
                "no physical verdict (meta['physics'])"
            )
        t = phys.get("failure_time")
        out["survived"] = phys["failure"] is None
        out["failure"] = phys["failure"] or ""
        out["failure_time_s"] = math.nan if t is None else float(t)
        out["failure_detail"] = phys.get("detail") or ""
    for key in CONTACT_KEYS:
        if key in meta:
            out[key] = math.nan if meta[key] is None else float(meta[key])
    return out


def _contact(desc: dict):
    from lab.core.contact import Contact

    return Contact(**desc.get("contact", {}))


def _trajectory_blob(traj, dt_s: float | None) -> bytes | None:
    """The trajectory's frame every ``dt_s`` [s] (whole records), stored with the case;
    None when the case keeps no trajectory."""
    from lab.engine.store import frame_to_bytes

    if not dt_s:
        return None
    every = max(1, int(round(dt_s / traj.meta["record_dt"])))
    return frame_to_bytes(traj.to_frame(every=every))


def _run_bound(desc: dict):
    from lab.analysis.bound import recoverability_bound
    from lab.core.failure import FailureCriteria

    model = _model(desc["model"])
    p = desc["disturbance_point"]
    criteria = FailureCriteria(**desc["failure"])
    res = recoverability_bound(
        model,
        disturbance_point=(p["link"], p["at_frac"]),
        foot=criteria.foot_m,
        criteria=criteria,
        **desc["params"],
    )
    return {
        "bound_Ns": float(res.impulse_Ns),
        "bound_success": bool(getattr(res, "success", True)),
        "bound_status": str(getattr(res, "status", "")),
    }, None


def _run_python(desc: dict):
    """A Python study (:mod:`lab.engine.python_study`): the module's ``run(study,
    **variant)``; its summary is the result, its trajectory the frame."""
    import importlib

    res = importlib.import_module(desc["module"]).run(desc["study"], **desc["variant"])
    return dict(res["summary"]), res.get("trajectory")


def _run_kernel_ray(desc: dict):
    """The kernel along ``desc["direction"]`` (:func:`lab.analysis.kernel.kernel_ray`)."""
    from lab.analysis.kernel import kernel_ray
    from lab.core.failure import FailureCriteria

    criteria = FailureCriteria(**desc["failure"])
    res = kernel_ray(
        _model(desc["model"]),
        desc["direction"],
        foot=criteria.foot_m,
        criteria=criteria,
        **desc["params"],
    )
    return {
        "kernel_scale": float(res.scale),
        "kernel_success": bool(res.success),
        "kernel_status": str(res.status),
        "kernel_wall_s": float(res.wall_time_s),
        "max_scaled_violation": float(res.max_scaled_violation),
    }, None


def _run_kernel_rays(desc: dict):
    """The kernel along every ``desc["directions"]`` in order, each ray warm-started
    from its neighbour (:func:`lab.analysis.kernel.kernel_rays`): lists, one per ray."""
    from lab.analysis.kernel import kernel_rays
    from lab.core.failure import FailureCriteria

    criteria = FailureCriteria(**desc["failure"])
    res = kernel_rays(
        _model(desc["model"]),
        desc["directions"],
        foot=criteria.foot_m,
        criteria=criteria,
        **desc["params"],
    )
    return {
        "kernel_scale": [float(r.scale) for r in res],
        "kernel_success": [bool(r.success) for r in res],
        "kernel_status": [str(r.status) for r in res],
        "kernel_wall_s": [float(r.wall_time_s) for r in res],
        "kernel_iterations": [int(r.iterations) for r in res],
        "max_scaled_violation": [float(r.max_scaled_violation) for r in res],
    }, None


# case kind -> desc -> (result, Trajectory or None)
CASE_KINDS = {
    "trial": _run_trial,
    "bound": _run_bound,
    "python": _run_python,
    "kernel_ray": _run_kernel_ray,
    "kernel_rays": _run_kernel_rays,
}


def run_case(desc: dict) -> dict:
    """Run one case from its description (in a worker).  Never raises: an exception
    or a non-finite state becomes ``status = "error"`` with the error text.  A case
    that keeps its trajectory (``trajectory_dt_s``) stores its frame, built here."""
    import traceback

    t0 = time.perf_counter()
    rec = {"key": case_key(desc), "worker": f"{socket.gethostname()}:{os.getpid()}"}
    try:
        with _LOCK:
            run = CASE_KINDS.get(desc["kind"])
            if run is None:
                raise ValueError(
                    f"case kind = {desc['kind']!r} is not allowed: choose one of "
                    f"{', '.join(map(repr, CASE_KINDS))}"
                )
            result, traj = run(desc)
            blob = _trajectory_blob(traj, desc.get("trajectory_dt_s")) if traj is not None else None
        rec.update(status="ok", result=result, trajectory=blob, error=None)
    except Exception as err:  # noqa: BLE001 - recorded, the study goes on
        tb = traceback.format_exc(limit=4)
        rec.update(
            status="error", result=None, trajectory=None, error=f"{type(err).__name__}: {err}\n{tb}"
        )
    rec["wall_s"] = time.perf_counter() - t0
    return rec
