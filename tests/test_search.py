"""The search for the largest survivable impulse (lab.engine.search), against plain
threshold functions whose answer is known in closed form: survival ``x <= t`` on the
grid ``low + k * resolution`` has its largest survivor at ``low + floor((t - low) /
resolution) * resolution`` and its first failure one step above."""

from __future__ import annotations

import math

import pytest

from lab.engine import study as S
from lab.engine.search import Search, bisect


def spec(low=0.0, high=30.0, resolution=0.5, probes=7):
    return S.SearchSpec(low_Ns=low, high_Ns=high, resolution_Ns=resolution, probes=probes)


@pytest.mark.parametrize("t", [0.3, 1.0, 7.26, 12.5, 19.99, 29.4])
@pytest.mark.parametrize("probes", [3, 7, 11])
def test_bisection_brackets_a_known_threshold(t, probes):
    s = bisect(spec(probes=probes), lambda x: x <= t)
    out = s.summary()
    k = math.floor(t / 0.5 + 1e-9)  # the grid index of the largest survivor
    assert out["outcome"] == "bracketed"
    assert out["max_impulse_Ns"] == pytest.approx(0.5 * k, abs=1e-12)  # grid rounding only
    assert out["first_failure_Ns"] == pytest.approx(0.5 * (k + 1), abs=1e-12)
    assert out["monotone"] and out["probe_errors"] == 0


def test_the_grid_starts_at_low():
    s = bisect(spec(low=10.0, high=20.0, resolution=0.25), lambda x: x <= 13.6)
    assert s.summary()["max_impulse_Ns"] == pytest.approx(13.5, abs=1e-12)
    assert s.value(0) == 10.0


def test_a_bisection_costs_the_probes_plus_log2_of_a_probe_gap():
    # 7 probes on 60 steps: gaps of 10 steps, so at most ceil(log2 10) = 4 bisection steps
    s = bisect(spec(), lambda x: x <= 17.2)
    assert len(s.results) <= 7 + 4
    assert s.estimate() == 7 + 4


def test_the_bracket_ends():
    top = bisect(spec(), lambda x: True).summary()
    assert top["outcome"].startswith("survived the whole bracket")
    assert top["max_impulse_Ns"] == 30.0 and math.isnan(top["first_failure_Ns"])
    low = bisect(spec(), lambda x: False).summary()
    assert low["outcome"] == "failed at the bracket's low end"
    assert math.isnan(low["max_impulse_Ns"]) and low["first_failure_Ns"] == 0.0


def test_a_survival_above_a_failure_is_reported_and_the_edge_is_below_the_first():
    # fails on (4, 6), survives again above: the probes at 0, 5, 10, ... see 5 fail
    # and 10 survive; the result is the edge below the first failure
    s = bisect(spec(), lambda x: not (4.0 < x < 6.0))
    out = s.summary()
    assert not out["monotone"]
    assert out["max_impulse_Ns"] == 4.0 and out["first_failure_Ns"] == 4.5
    assert "10" in out["non_monotone_Ns"].split()


def test_an_errored_probe_counts_as_a_failure():
    s = Search(spec())
    while not s.done:
        for k in s.wanted():
            x = s.value(k)
            s.feed(k, x <= 12.0 and x != 10.0, "boom" if x == 10.0 else None)
    out = s.summary()
    assert out["probe_errors"] == 1 and out["max_impulse_Ns"] == 9.5
