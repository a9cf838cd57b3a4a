"""balance-lab: humanoid balance controllers compared, after Stephens (IROS 2007)."""

from lab.bound import BoundResult, recoverability_bound
from lab.disturbances import Impulse, Push
from lab.failure import FailureCriteria
from lab.human import compare_human
from lab.imperfections import Actuation, Sensing, perturbed
from lab.models import Model, build_model, double_pendulum, planar_biped
from lab.params import ChainParams, Link
from lab.runner import run_studies, run_study
from lab.simulate import Trajectory, simulate
from lab.store import read_cases

__all__ = [
    "Actuation",
    "BoundResult",
    "Sensing",
    "perturbed",
    "ChainParams",
    "FailureCriteria",
    "Impulse",
    "Link",
    "Model",
    "Push",
    "Trajectory",
    "build_model",
    "compare_human",
    "double_pendulum",
    "planar_biped",
    "read_cases",
    "recoverability_bound",
    "run_studies",
    "run_study",
    "simulate",
]
