"""Robustness studies through the runner: imperfections declared in the
study file, the ideal case reproduced exactly, seeds reproducible on any executor."""

import math

import numpy as np
import pandas as pd
import pytest

from lab.analysis.robustness import ranking
from lab.engine import executors, plan
from lab.engine import runner as R
from lab.engine import study as S
from lab.engine import table as T

SEARCH = {"low_Ns": 0.0, "high_Ns": 30.0, "resolution_Ns": 0.5, "probes": 7}
IDEAL = {
    "study": {"name": "ideal"},
    "disturbance": {"kind": "impulse"},
    "search": SEARCH,
    "controller": [{"name": "lqr"}, {"name": "copr"}],
}
METRICS = ["max_impulse_Ns", "first_failure", "max_cop_m", "max_q1_rad", "effort_N2m2s"]


def run(*studies, **kw):
    kw.setdefault("executor", executors.SerialExecutor())
    kw.setdefault("window", 1)
    results, _ = R.execute(list(studies), **kw)
    return {name: res.table for name, res in results.items()}


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("robust")


def test_no_imperfection_reproduces_the_ideal_study_exactly(store_dir):
    robust = dict(
        IDEAL,
        study={"name": "robust"},
        imperfection=[
            {"name": "ideal"},
            {
                "name": "all zero",
                "sensing": {"noise_q_rad": 0.0, "noise_v_radps": 0.0, "delay_s": 0.0},
                "actuation": {"lag_s": 0.0},
                "plant": {"mass": 0.0, "length": 0.0, "com": 0.0},
            },
        ],
    )
    t = run(S.from_dict(IDEAL), S.from_dict(robust), out=store_dir)
    ideal = t["ideal"].set_index("controller")
    for name in ("ideal", "all zero"):
        rows = t["robust"][t["robust"]["imperfection"] == name].set_index("controller")
        for col in METRICS:
            pd.testing.assert_series_equal(rows[col], ideal[col], check_names=False)


def test_imperfections_change_the_result_and_seeds_repeat_on_any_executor(store_dir):
    st = S.from_dict(
        dict(
            IDEAL,
            study={"name": "noisy"},
            controller=[{"name": "lqr"}],
            imperfection=[
                {
                    "name": "noise",
                    "sensing": {"noise_q_rad": 2e-3, "noise_v_radps": 2e-2},
                    "seeds": [0, 1],
                },
                {"name": "delay 20 ms", "sensing": {"delay_s": 0.02}},
                {"name": "torso +20 %", "plant": {"mass": [0.0, 0.2]}},
            ],
        )
    )
    ideal_lqr = S.from_dict(dict(IDEAL, controller=[{"name": "lqr"}]))
    both = run(st, ideal_lqr, out=store_dir / "a")
    serial, ideal = both["noisy"], both["ideal"]
    with executors.make_executor(jobs=2) as (pool, _, window):
        pooled = run(st, out=store_dir / "b", executor=pool, window=window)["noisy"]
    pd.testing.assert_frame_equal(
        serial.drop(columns=list(T.TIMING_COLUMNS) + ["case_key"], errors="ignore"),
        pooled.drop(columns=list(T.TIMING_COLUMNS) + ["case_key"], errors="ignore"),
    )
    assert list(serial["seed"].fillna(-1)) == [0, 1, -1, -1]
    # every imperfection moves the largest survivable impulse off the ideal one
    assert (serial["max_impulse_Ns"] != ideal["max_impulse_Ns"].iloc[0]).all()
    assert serial["paper_note"].eq("the paper has no imperfect case").all()


def test_grid_points_and_directions_expand_into_cases():
    st = S.from_dict(
        {
            "study": {"name": "g"},
            "disturbance": {
                "kind": "push",
                "points": [[-1, 0.5], [0, 1.0]],
                "directions": [1, -1],
                "force_N": [100.0, 200.0],
                "duration_s": [0.1],
            },
            "controller": [{"name": "lqr"}],
        }
    )
    cases = plan.grid_disturbances(st)
    assert len(cases) == 2 * 2 * 2
    assert {(c["link"], c["at_frac"]) for c in cases} == {(-1, 0.5), (0, 1.0)}
    assert sorted({c["force_N"] for c in cases}) == [-200.0, -100.0, 100.0, 200.0]


@pytest.mark.parametrize(
    "extra, match",
    [
        ({"sensing": {"noise_rad": 1.0}}, "noise_rad"),
        ({"imperfection": [{"name": "a", "sensing": {"delay_s": -1.0}}]}, "delay_s = -1.0"),
        ({"imperfection": [{"name": "a", "plant": {"weight": 0.1}}]}, "weight"),
        ({"imperfection": [{"name": "a", "plant": {"mass": 2.0}}]}, "mass = 2.0"),
        ({"imperfection": [{"sensing": {}}]}, "name"),
        ({"imperfection": [{"name": "a", "seeds": [-1]}]}, "seeds"),
    ],
)
def test_bad_imperfections_name_the_file_and_key(extra, match):
    with pytest.raises(ValueError, match=match) as err:
        S.from_dict({**IDEAL, **extra}, file="robust.toml")
    assert "robust.toml" in str(err.value)


def test_ranking_from_a_constructed_table():
    t = pd.DataFrame(
        {
            "controller": ["a", "b", "a", "b", "a", "b"],
            "variant": ["default"] * 6,
            "imperfection": ["ideal", "ideal", "noise", "noise", "noise", "noise"],
            "max_impulse_Ns": [10.0, 20.0, 8.0, 5.0, 6.0, 7.0],
        }
    )
    r = ranking(t).set_index(["imperfection", "controller"])
    assert r.loc[("ideal", "b"), "rank"] == 1 and r.loc[("ideal", "a"), "rank"] == 2
    assert r.loc[("noise", "a"), "max_impulse_Ns"] == 7.0  # median over the two seeds
    assert r.loc[("noise", "a"), "max_impulse_min_Ns"] == 6.0
    assert r.loc[("noise", "a"), "rank"] == 1  # 7.0 beats b's median of 6.0
    assert r.loc[("noise", "b"), "fraction_of_ideal"] == pytest.approx(6.0 / 20.0)
    assert math.isclose(r.loc[("noise", "a"), "ideal_max_impulse_Ns"], 10.0)
    # a search that failed at its low end (NaN) ranks last instead of breaking the table
    t.loc[1, "max_impulse_Ns"] = math.nan
    assert ranking(t).set_index(["imperfection", "controller"]).loc[("ideal", "b"), "rank"] == 2


def test_push_map_plot_is_written(tmp_path):
    from lab.core.models import double_pendulum
    from lab.reports.plots import plot_push_map

    F, T = np.meshgrid([100.0, 300.0, 900.0], [0.02, 0.1, 0.5], indexing="ij")
    t = pd.DataFrame(
        {
            "controller": "copr",
            "variant": "default",
            "force_N": F.ravel(),
            "duration_s": T.ravel(),
            "survived": (F * T).ravel() < 40.0,
        }
    )
    path = plot_push_map(t, tmp_path / "map.png", double_pendulum())
    assert path.stat().st_size > 10_000
