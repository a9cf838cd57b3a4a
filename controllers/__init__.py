"""The controller family behind one small interface (see :mod:`controllers.base`).

>>> import controllers, lab
>>> ctrl = controllers.make("copr", lab.double_pendulum(), k_CoP=100)
"""

from controllers.base import Command, ContinuousController, Law, SampledController
from controllers.registry import available, default_model, make, parameters, register

# Importing the modules fills the registry.
from controllers import lqr, saturation, copr, copr_hip, tracking, clqr, nmpc, nmpc_rt  # noqa: E402,F401  isort: skip

__all__ = [
    "Command",
    "ContinuousController",
    "Law",
    "SampledController",
    "available",
    "default_model",
    "make",
    "parameters",
    "register",
]
