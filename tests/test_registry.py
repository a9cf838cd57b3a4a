"""Tests over the whole controller registry, and the README's example variant."""

import re
from pathlib import Path

import numpy as np
import pytest

import controllers
import lab
from controllers import registry
from controllers.base import Controller

README = Path(__file__).parents[1] / "README.md"
PAPER_CONTROLLERS = {"lqr", "lqr_sat", "clqr", "copr"}


def test_the_papers_four_controllers_are_registered():
    """Section III.A, Fig. 6 compares exactly these four."""
    assert PAPER_CONTROLLERS <= set(controllers.available())


@pytest.fixture(scope="module")
def models():
    return {}


@pytest.mark.parametrize("name", controllers.available())
def test_every_controller_balances_a_5Ns_push_deterministically(name, models):
    key = registry._DEFAULT_MODEL[name]
    model = models.setdefault(key, controllers.default_model(name))
    ctrl = controllers.make(name, model)
    assert ctrl.kind in ("continuous", "sampled")
    # a controller may need its own start state and criteria (the biped's bent knees);
    # the protocol declares default_trial (None: the lab's defaults suit it)
    assert isinstance(ctrl, Controller), f"{name}: subclass its protocol (controllers.base)"
    trial = ctrl.default_trial() or {}
    a = lab.simulate(model, ctrl, lab.Impulse(5.0), **trial)
    assert a.recovered, f"{name}: {a.failure} {a.failure_detail}"
    b = lab.simulate(model, ctrl, lab.Impulse(5.0), **trial)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.tau, b.tau)


def test_unknown_controller_lists_the_available_ones():
    with pytest.raises(ValueError, match="available: .*copr.*lqr"):
        controllers.make("pid", lab.double_pendulum())


def test_unknown_parameter_lists_the_allowed_ones():
    with pytest.raises(ValueError, match=r"unknown parameter\(s\) \['kCoP'\].*allowed: .*k_CoP"):
        controllers.make("copr", lab.double_pendulum(), kCoP=10)


def test_parameters_are_introspectable():
    params = controllers.parameters("copr")
    assert params["k_CoP"] == 100.0 and params["k_CMp"] == 400.0  # Table I


def readme_example() -> str:
    text = README.read_text()
    m = re.search(r"<!-- example-controller -->\s*```python\n(.*?)```", text, re.S)
    assert m, "README.md lost its example controller block"
    return m.group(1)


def test_readme_example_controller_is_ten_lines_and_works():
    code = readme_example()
    lines = [ln for ln in code.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    assert len(lines) <= 14  # "a complete ten-line example", give or take imports
    before = set(controllers.available())
    namespace: dict = {}
    try:
        exec(compile(code, str(README), "exec"), namespace)
        (new,) = set(controllers.available()) - before
        model = lab.double_pendulum()
        ctrl = controllers.make(new, model)
        tr = lab.simulate(model, ctrl, lab.Impulse(5.0))
        assert tr.recovered, tr.failure_detail
    finally:
        for name in set(controllers.available()) - before:
            registry._REGISTRY.pop(name)
            registry._DEFAULT_MODEL.pop(name)
