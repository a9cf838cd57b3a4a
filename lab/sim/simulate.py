"""The one entry point of the simulators: :func:`simulate` -> :class:`Trajectory`.

:func:`simulate` checks its arguments once, builds a :class:`lab.sim.trial.Trial` and
hands it to ``run(trial)`` of the engine it names (:data:`lab.sim.engines.ENGINES`):
adding an engine is a new module and a line there, never a branch here.  An engine
that stands the chain on a foot body declares ``FOOT = True`` (the default); its
contact is then checked against the step.  The lab's own engine is
:mod:`lab.sim.engines.lab`; :class:`Trajectory` lives in :mod:`lab.sim.trajectory`.
"""

from __future__ import annotations

import importlib

import numpy as np

from lab.core.contact import Contact
from lab.core.disturbances import Impulse, Push
from lab.core.failure import FailureCriteria
from lab.core.params import check_positive
from lab.sim.engines import ENGINES, check_engine
from lab.sim.imperfections import Actuation, Sensing, check_latency
from lab.sim.trajectory import Trajectory, frame_columns
from lab.sim.trial import Trial

__all__ = ["MAX_STEPS", "Trajectory", "frame_columns", "simulate"]

# The most steps one trial may take: the per-step disturbance channels are arrays of
# this length (80 MB each at 10^7), and 10^7 RK4 steps are about a minute and a half of
# compiled rollout; the lab's trials are 5 * 10^4.
MAX_STEPS = 10**7


def simulate(
    model,
    controller,
    disturbance=None,
    *,
    t_final: float = 5.0,
    dt: float = 1e-4,
    x0=None,
    criteria: FailureCriteria | None = None,
    record_dt: float = 1e-3,
    sensing: Sensing | None = None,
    actuation: Actuation | None = None,
    stop_on_failure: bool = False,
    latency: str | float = "ideal",
    engine: str | None = None,
    contact: Contact | None = None,
) -> Trajectory:
    """Simulate ``controller`` on ``model`` from ``x0`` (default upright rest) under
    ``disturbance`` (an :class:`Impulse`, a :class:`Push`, a list of them, or None).

    ``dt`` is the fixed RK4 step [s] and ``t_final`` the simulated time [s].  The
    trajectory is recorded every ``record_dt`` [s] (rounded to whole steps); failure
    detection still sees every step, through per-interval extremes of the CoP, the
    normal force and the friction ratio.

    ``sensing`` (noise, delay, finite-difference rates) and ``actuation`` (torque and
    rate limits, actuator lag, a control period for continuous controllers) make the
    trial imperfect (:mod:`lab.sim.imperfections`); left at None, or ideal, the trial runs
    exactly as without them.

    ``latency`` is the timing model (:func:`lab.sim.imperfections.check_latency`):
    ``"ideal"`` (the paper's setting, the default) applies each command at its own
    sample; ``"one_period"`` applies the command computed from the measurement at sample
    ``k`` from sample ``k + 1`` to ``k + 2``; a number is a fixed latency in seconds (a
    whole number of steps).  Until the first command arrives the actuators hold the
    static holding torque of the start state, ``N(q0, 0)`` of Eq. (1) (zero at upright
    rest).  A continuous controller with a latency is sampled at the actuation period
    (``Actuation.control_period_s``, default 1 ms) and its output delayed the same way:
    its measurement goes through a delay line of the latency (a continuous law has no
    solve to wait for, so the command of sample ``k`` is the law applied to the
    measurement of sample ``k``, acting one latency later).  The measured solve time of
    every sample stays in ``info``; ``meta`` records the latency and the budget it allows
    (:func:`lab.sim.imperfections.latency_budget_s`).

    ``stop_on_failure`` ends a sampled controller's trial at the control period in
    which it fails (the rest of the record is NaN: not simulated); a QP controller
    otherwise keeps solving for seconds after a fall.  Continuous controllers are one
    compiled rollout and always run to ``t_final``.

    ``engine`` names the simulator (:data:`lab.sim.engines.ENGINES`) and must be one of
    ``model.engines``; None takes the model's first (``"lab"``, the lab's compiled RK4,
    for the planar chains; ``"mujoco"`` for a robot); ``contact``
    (a :class:`lab.core.contact.Contact`, default ``Contact()``) declares the foot of
    the engines that have one.  ``meta["engine"]`` names the engine that ran.
    """
    engines = tuple(getattr(model, "engines", ()))
    engine = check_engine((engines[0] if engines else "lab") if engine is None else engine)
    if engine not in engines:
        raise ValueError(
            f"engine = {engine!r} is not allowed for model {getattr(model, 'name', model)!r}: "
            f"it runs on {', '.join(map(repr, engines)) or 'no engine'}"
        )
    if contact is None:
        contact = Contact()
    elif not isinstance(contact, Contact):
        raise ValueError(
            f"contact = {contact!r} is not allowed: use lab.core.contact.Contact or None"
        )
    # as floats: a huge Python int (2**63) overflowed numpy's integer arithmetic
    t_final = check_positive("t_final", t_final)
    dt = check_positive("dt", dt)
    record_dt = check_positive("record_dt", record_dt)
    n_steps = t_final / dt
    if n_steps > MAX_STEPS:
        raise ValueError(
            f"t_final = {t_final!r} is not allowed with dt = {dt!r}: {n_steps:.3g} steps, at "
            f"most {MAX_STEPS:.0e}"
        )
    n_steps = int(round(n_steps))
    if n_steps < 1 or abs(n_steps * dt - t_final) > 1e-9 * max(1.0, t_final):
        raise ValueError(
            f"t_final = {t_final!r} is not allowed with dt = {dt!r}: t_final must be a whole "
            "number of steps"
        )
    if controller.model.nq != model.nq:
        raise ValueError(
            f"controller was built for a model with nq = {controller.model.nq}, "
            f"but the simulated model has nq = {model.nq}"
        )
    try:
        x0 = np.zeros(model.nx) if x0 is None else np.asarray(x0, dtype=float).ravel()
    except (TypeError, ValueError):
        raise ValueError(
            f"x0 = {x0!r} is not allowed: it must be {model.nx} finite numbers"
        ) from None
    if x0.shape != (model.nx,) or not np.isfinite(x0).all():
        raise ValueError(f"x0 = {x0!r} is not allowed: it must be {model.nx} finite numbers")
    dists = disturbance if isinstance(disturbance, (list, tuple)) else [disturbance]
    dists = tuple(d for d in dists if d is not None)
    for d in dists:
        if not isinstance(d, (Impulse, Push)):
            raise ValueError(f"disturbance = {d!r} is not allowed: use lab.Impulse or lab.Push")
        model.check_link(d.link)
    kind = getattr(controller, "kind", None)
    if kind not in ("continuous", "sampled"):
        raise ValueError(
            f"controller = {controller!r} is not allowed: its kind must be 'continuous' or "
            "'sampled' (see controllers.base)"
        )
    module = _engine(engine)
    if getattr(module, "FOOT", True):
        contact.check_step(dt)
    trial = Trial(
        model=model,
        controller=controller,
        disturbances=dists,
        t_final=t_final,
        dt=dt,
        n_steps=n_steps,
        x0=x0,
        criteria=criteria or FailureCriteria(),
        record_dt=record_dt,
        sensing=sensing or Sensing(),
        actuation=actuation or Actuation(),
        latency=check_latency(latency),
        stop_on_failure=stop_on_failure,
        engine=engine,
        contact=contact,
    )
    return module.run(trial)


def _engine(name: str):
    """The module of engine ``name`` (already checked), or a ``ValueError`` if this
    installation cannot import it."""
    try:
        return importlib.import_module(ENGINES[name])
    except ModuleNotFoundError as e:
        raise ValueError(f"engine = {name!r} is not available here: {e}") from None
