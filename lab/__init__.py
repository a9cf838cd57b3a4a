"""balance-lab: humanoid balance controllers compared, after Stephens (IROS 2007).

The package face.  ``import lab`` is light: every name below is imported on first
use, from the layer that owns it (see the layout section of the README and
``tests/test_layers.py``)::

    lab.core      parameters, the paper's data, model builders, disturbances, failure
    lab.sim       simulate over its engines (lab, mujoco), rollouts, imperfections, metrics
    lab.trajopt   the spline transcription shared by the bound and the planners
    lab.analysis  the recoverability bound, analytic references, robustness, human fit
    lab.engine    study schema, the run session of every kind of study, cases,
                  executors, search, store, tables
    lab.reports   export, plots, animations (render what the store holds)
    lab.cli       the ``balance-lab`` command, one module per command group
    lab.run       run studies, then write their reports (``lab.run_study``)
    controllers   the controller protocol (``controllers/base.py``) and the registry
"""

from __future__ import annotations

import importlib

# public name -> the module that defines it
_EXPORTS = {
    "Actuation": "lab.sim.imperfections",
    "BoundResult": "lab.analysis.bound",
    "ChainParams": "lab.core.params",
    "FailureCriteria": "lab.core.failure",
    "Impulse": "lab.core.disturbances",
    "KernelResult": "lab.analysis.kernel",
    "Link": "lab.core.params",
    "Model": "lab.core.models",
    "Push": "lab.core.disturbances",
    "Sensing": "lab.sim.imperfections",
    "Trajectory": "lab.sim.simulate",
    "build_model": "lab.core.models",
    "compare_human": "lab.analysis.human",
    "kernel_ray": "lab.analysis.kernel",
    "double_pendulum": "lab.core.models",
    "make_model": "lab.core.models",
    "perturbed": "lab.sim.imperfections",
    "planar_biped": "lab.core.models",
    "read_cases": "lab.engine.store",
    "recoverability_bound": "lab.analysis.bound",
    "run_studies": "lab.run",
    "run_study": "lab.run",
    "simulate": "lab.sim.simulate",
}
_SUBPACKAGES = ("core", "sim", "trajopt", "analysis", "engine", "reports", "cli")

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value  # later look-ups skip this function
        return value
    if name in _SUBPACKAGES:
        return importlib.import_module(f"lab.{name}")
    raise AttributeError(f"module 'lab' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS, *_SUBPACKAGES])
