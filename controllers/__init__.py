"""The controller family behind one small interface (see :mod:`controllers.base`).

>>> import controllers, lab
>>> ctrl = controllers.make("copr", lab.double_pendulum(), k_CoP=100)

Controllers from outside the lab are plug-ins (:mod:`controllers.registry`).
"""

from controllers.base import Command, ContinuousController, Law, SampledController
from controllers.registry import (
    available,
    default_model,
    load_entry_points,
    load_plugins,
    make,
    parameters,
    register,
)

# Importing the modules fills the registry: first the lab's own controllers...
from controllers import lqr, saturation, copr, copr_hip, tracking, clqr, nmpc, nmpc_rt, wholebody  # noqa: E402,F401  isort: skip

# ...then the installed plug-ins (entry-point group ``balance_lab.controllers``).
load_entry_points()

__all__ = [
    "Command",
    "ContinuousController",
    "Law",
    "SampledController",
    "available",
    "default_model",
    "load_entry_points",
    "load_plugins",
    "make",
    "parameters",
    "register",
]
