"""Export (lab.reports.export): a study's folder from its result.  The table.csv
round-trips every float exactly, the notes (the result's and the plots' failures)
reach table.md and the manifest, trajectories are named by their rows, and the
terminal summary follows the study's kind as the result states it."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from lab.engine.session import RunStats
from lab.engine.store import Store, frame_to_bytes
from lab.engine.table import StudyTable
from lab.reports import export


def fake_study(plots=(), trajectories=False, name="s"):
    return SimpleNamespace(
        name=name,
        title="a study",
        path="(test)",
        failure=(("foot_m", (-0.1, 0.1)),),
        output=SimpleNamespace(plots=plots, trajectories=trajectories, latex=False),
        as_dict=lambda: {"name": name},
    )


def grid_table(keys=("", "")):
    return pd.DataFrame(
        {
            "controller": ["lqr", "copr"],
            "variant": ["default", "k=1"],
            "impulse_Ns": [0.1 + 0.2, -5.0],
            "survived": [True, False],
            "failure": ["", "cop"],
            "paper_max_impulse_Ns": [math.nan, 23.0],
            "case_key": list(keys),
        }
    )


def test_markdown_leaves_nan_empty_and_puts_the_notes_below():
    text = export.to_markdown(pd.DataFrame({"a": [math.nan, 1.23456789]}), ["n1", "n2"])
    assert "nan" not in text and "1.23457" in text
    assert text.rstrip().splitlines()[-2:] == ["Note: n1", "Note: n2"]


def test_write_study_writes_the_table_exactly_and_every_note(tmp_path):
    res = StudyTable(grid_table(), ["from the run"], [], kind="grid")
    with Store(tmp_path) as store, pytest.warns(UserWarning):
        st = fake_study(plots=("sweep",))
        folder = export.write_study(st, res, tmp_path / "s", RunStats(), store)
    back = pd.read_csv(folder / "table.csv", keep_default_na=False, na_values=[""])
    assert back["impulse_Ns"][0] == 0.1 + 0.2  # shortest round-trip floats: bit for bit
    assert math.isnan(back["paper_max_impulse_Ns"][0])
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["notes"][0] == "from the run"
    assert manifest["notes"][1].startswith("plot 'sweep' failed")  # no max_cop_m column
    md = (folder / "table.md").read_text()
    assert "Note: from the run" in md and "Note: plot 'sweep' failed" in md
    assert res.notes == ["from the run"]  # the result is left as it was


def test_trajectories_are_named_by_their_rows(tmp_path):
    frame = pd.DataFrame({"t_s": [0.0, 0.01], "q0_rad": [0.0, 0.002]})
    with Store(tmp_path) as store:
        for key in ("ka", "kb"):
            store.put(
                {"key": key, "status": "ok", "result": {}, "trajectory": frame_to_bytes(frame)},
                {"k": key},
            )
        res = StudyTable(grid_table(("ka", "kb")), [], ["ka", "kb"], kind="grid")
        names = export.write_trajectories(res, tmp_path / "t", store)
        assert names == ["trajectories/lqr_default_0.3Ns.csv", "trajectories/copr_k=1_-5Ns.csv"]
        one = StudyTable(pd.DataFrame({"study": ["paper-fig15"], "x": [1.0]}), [], ["ka"])
        one.kind = "python"
        assert export.write_trajectories(one, tmp_path / "p", store) == [
            "trajectories/paper-fig15.csv"
        ]
    got = pd.read_csv(tmp_path / "t" / "lqr_default_0.3Ns.csv")
    np.testing.assert_array_equal(got["q0_rad"], frame["q0_rad"])


def test_the_summary_follows_the_kind():
    py = StudyTable(pd.DataFrame({"study": ["s"], "a": [1.0], "b": ["x"]}), kind="python")
    assert list(export.summary(py)["quantity"]) == ["a", "b"]
    cover = pd.DataFrame({"slice": ["push"], "controller": ["lqr"], "coverage": [0.1]})
    atlas = StudyTable(pd.DataFrame({"slice": ["push"]}), kind="atlas", extra={"coverage": cover})
    assert export.summary(atlas) is cover
    grid = StudyTable(grid_table(), kind="grid")
    assert list(export.summary(grid)["controller"]) == ["lqr", "copr"]
