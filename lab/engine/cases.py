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
import os
import socket
import threading
import time
from collections.abc import Iterable

from lab.core.disturbances import from_description
from lab.core.paper import ROOT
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


def _run_trial(desc: dict) -> tuple[dict, bytes | None]:
    from lab.core.failure import FailureCriteria
    from lab.engine.store import frame_to_bytes
    from lab.sim.imperfections import Actuation, Sensing
    from lab.sim.metrics import trajectory_metrics
    from lab.sim.simulate import simulate

    model, ctrl = _controller(desc["model"], desc["controller"], desc.get("plugins", ()))
    f = dict(desc["failure"])
    f["foot_m"] = tuple(f["foot_m"])
    criteria = FailureCriteria(**f)
    sim = desc["simulation"]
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
        stop_on_failure=True,  # the metrics stop at the failure anyway
        latency=desc.get("timing", {}).get("latency", "ideal"),
        x0=desc.get("x0"),  # a start state (the atlas); absent: upright rest
    )
    period = getattr(ctrl, "period_s", None) if ctrl.kind == "sampled" else None
    metrics = trajectory_metrics(traj, criteria, period)
    blob = None
    if desc.get("trajectory_dt_s"):
        every = max(1, int(round(desc["trajectory_dt_s"] / traj.meta["record_dt"])))
        blob = frame_to_bytes(traj.to_frame(every=every))
    return metrics, blob


def _run_bound(desc: dict) -> tuple[dict, None]:
    from lab.analysis.bound import recoverability_bound
    from lab.core.failure import FailureCriteria

    model = _model(desc["model"])
    p = desc["disturbance_point"]
    f = dict(desc["failure"])
    f["foot_m"] = tuple(f["foot_m"])
    res = recoverability_bound(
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


def _run_python(desc: dict) -> tuple[dict, bytes | None]:
    """A Python study (:mod:`lab.engine.python_study`): the module's ``run(study,
    **variant)``; its summary is the result, its trajectory the frame."""
    import importlib

    from lab.engine.store import frame_to_bytes

    res = importlib.import_module(desc["module"]).run(desc["study"], **desc["variant"])
    blob = None
    if desc.get("trajectory_dt_s"):
        traj = res["trajectory"]
        every = max(1, int(round(desc["trajectory_dt_s"] / traj.meta["record_dt"])))
        blob = frame_to_bytes(traj.to_frame(every=every))
    return dict(res["summary"]), blob


def _run_kernel_ray(desc: dict) -> tuple[dict, None]:
    """The kernel along ``desc["direction"]`` (:func:`lab.analysis.kernel.kernel_ray`)."""
    from lab.analysis.kernel import kernel_ray
    from lab.core.failure import FailureCriteria

    f = dict(desc["failure"])
    f["foot_m"] = tuple(f["foot_m"])
    res = kernel_ray(
        _model(desc["model"]),
        desc["direction"],
        foot=f["foot_m"],
        criteria=FailureCriteria(**f),
        **desc["params"],
    )
    return {
        "kernel_scale": float(res.scale),
        "kernel_success": bool(res.success),
        "kernel_status": str(res.status),
        "kernel_wall_s": float(res.wall_time_s),
        "max_scaled_violation": float(res.max_scaled_violation),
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
            elif desc["kind"] == "python":
                result, blob = _run_python(desc)
            elif desc["kind"] == "kernel_ray":
                result, blob = _run_kernel_ray(desc)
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
