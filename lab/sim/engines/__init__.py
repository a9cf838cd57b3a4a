"""The simulation engines behind :func:`lab.simulate`, by name.

Each engine is one module with ``run(trial) -> Trajectory`` (a checked
:class:`lab.sim.trial.Trial` in, ``meta["engine"]`` set on the way out); adding one is a
new file and a line here.  A module that sets ``FOOT = False`` has no foot body, so
:func:`lab.simulate` does not check its ``contact`` against the step.  An engine that
calls a controller from Python reuses :mod:`lab.sim.sampling`.  ``lab`` is the lab's
own compiled RK4 with the paper's foot rule; ``mujoco`` stands the chain on a box foot
in MuJoCo.
"""

from __future__ import annotations

# engine name -> the module that implements it
ENGINES = {
    "lab": "lab.sim.engines.lab",
    "mujoco": "lab.sim.engines.mujoco",
}


def check_engine(name) -> str:
    """``name`` if it is an engine of :data:`ENGINES`, else a ``ValueError`` naming it."""
    if not isinstance(name, str) or name not in ENGINES:
        raise ValueError(
            f"engine = {name!r} is not allowed: choose one of {', '.join(map(repr, ENGINES))}"
        )
    return name
