"""Plots (lab.reports.plots): drawn from a study's result, and what could not be
drawn is returned, never written into the table."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pandas as pd
import pytest

from lab.engine.table import StudyTable
from lab.reports import plots


def search_table():
    return pd.DataFrame(
        {
            "controller": ["lqr", "copr"],
            "variant": ["default", "default"],
            "max_impulse_Ns": [8.5, 23.5],
            "paper_max_impulse_Ns": [math.nan, 23.0],
            "paper_note": ["bar chart only", "stated in text"],
            "bound_Ns": [math.nan, math.nan],
            "case_key": ["a", "b"],
        }
    )


def study(*kinds):
    return SimpleNamespace(
        name="s", title="s", failure=(("foot_m", (-0.1, 0.1)),), output=SimpleNamespace(plots=kinds)
    )


def test_slug_keeps_letters_digits_and_dash_dot_equals():
    assert plots.slug("lqr", "k=1.5 a/b", "-3Ns") == "lqr_k=1.5_a_b_-3Ns"


def test_make_plots_draws_what_it_can_and_returns_what_it_could_not(tmp_path):
    res = StudyTable(search_table(), ["a note"], ["a", "b"], kind="search")
    with pytest.warns(UserWarning, match="plot 'sweep' failed"):
        drawn, failed = plots.make_plots(study("bars", "sweep"), res, None, tmp_path)
    assert drawn == [tmp_path / "max_impulse.png"] and drawn[0].stat().st_size > 0
    # a search table has no max_cop_m: the sweep cannot be drawn, and says so
    assert len(failed) == 1 and failed[0].startswith("plot 'sweep' failed: KeyError")
    assert res.notes == ["a note"] and "notes" not in res.table.attrs


def test_the_tracking_plot_reads_the_results_case(tmp_path):
    class Store:
        def trajectory(self, key):
            return None if key != "k" else frame

    t = [0.0, 0.1, 0.2]
    cols = ["robot_hip_x_m", "model_hip_x_m", "robot_head_x_m", "model_head_x_m"]
    cols += [c.replace("_x_", "_z_") for c in cols]
    cols += [f"e_{p}_m" for p in plots.TRACKING_POINTS]
    cols += ["cop_m", "model_cop_m", "com_x_m", "model_com_x_m", "model_cm_des_m"]
    frame = pd.DataFrame({"t_s": t, **{c: [0.0, 0.01, 0.0] for c in cols}})
    res = StudyTable(pd.DataFrame({"study": ["s"]}), [], ["k"], kind="python")
    drawn, failed = plots.make_plots(study("tracking"), res, Store(), tmp_path)
    assert failed == [] and drawn == [tmp_path / "s.png"]
