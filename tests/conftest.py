"""Shared fixtures.  Session-scoped: a controller instance caches its compiled
closed loop (a ~0.5 s JIT compile), so sharing one across test files saves time."""

import pytest

import controllers
import lab


@pytest.fixture(scope="session")
def dip():
    """The Fig. 4 double pendulum (35 kg, 35 kg, 1 m, 1 m)."""
    return lab.double_pendulum()


@pytest.fixture(scope="session")
def lqr(dip):
    return controllers.make("lqr", dip)


@pytest.fixture(scope="session")
def copr(dip):
    """The paper's controller with Table I's gains."""
    return controllers.make("copr", dip)
