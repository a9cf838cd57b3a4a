"""The tidy table (lab.engine.table) from records, without simulating: a search fed
by a known threshold gives its row from the records at the bracket's ends, a grid
reads its rows from the store in the plan's order, the notes travel with the table,
and the contact columns follow their definitions."""

from __future__ import annotations

import math

import pytest

from lab.core.paper import paper_data
from lab.engine import plan
from lab.engine import study as S
from lab.engine import table as T
from lab.engine.search import Search
from lab.engine.store import Store, case_key

SEARCH = {
    "study": {"name": "t"},
    "disturbance": {"kind": "impulse"},
    "search": {"low_Ns": 0.0, "high_Ns": 30.0, "resolution_Ns": 0.5, "probes": 7},
    "controller": [{"name": "copr"}],
}


def record(key, survived, failure="", **extra):
    result = {
        "survived": survived,
        "failure": failure,
        "failure_time_s": math.nan if survived else 0.3,
        "failure_detail": "",
        "max_cop_m": 0.01,
        **extra,
    }
    return {"key": key, "status": "ok", "result": result, "error": None}


def searched(threshold, extra=lambda x: {}):
    """A finished SearchRow whose trials survive up to ``threshold`` [N s]."""
    st = S.from_dict(SEARCH)
    c = st.controllers[0]
    static, number = T.static_columns(st, c, paper_data())
    row = plan.SearchRow(static, number, Search(st.search), (c.name, c.variant))
    while not row.search.done:
        for k in row.search.wanted():
            x = row.search.value(k)
            ok = x <= threshold
            row.records[k] = record(f"k{k}", ok, "" if ok else "cop", **extra(x))
            row.search.feed(k, ok)
    return st, row


def test_a_search_row_comes_from_the_records_at_the_brackets_ends():
    st, row = searched(12.3)
    res = T.study_table(plan.StudyRun(st, searches=[row]))
    assert isinstance(res, T.StudyTable) and res.kind == "search"
    r = res.table.iloc[0]
    assert r["max_impulse_Ns"] == 12.0 and r["first_failure_Ns"] == 12.5
    assert r["case_key"] == f"k{row.search.lo}" and res.case_keys == [r["case_key"]]
    assert r["first_failure"] == "cop" and r["first_failure_time_s"] == 0.3
    # copr's number is the paper's (Section III.A), and the difference follows from it
    assert r["paper_max_impulse_Ns"] == 23.0 and r["diff_from_paper_Ns"] == 12.0 - 23.0
    assert math.isnan(r["bound_Ns"]) and "first_foot_roll_Ns" not in res.table


def test_the_bound_notes_travel_with_the_table_not_the_run():
    st, row = searched(12.3)
    run = plan.StudyRun(st, searches=[row], bound={"status": "error", "error": "IPOPT\nx"})
    res = T.study_table(run)
    assert res.notes == ["bound_Ns is NaN: lab.recoverability_bound failed: IPOPT"]
    assert run.notes == []  # tabulating twice gives the same notes
    run.bound = {"status": "ok", "result": {"bound_Ns": 24.0, "bound_status": "ok"}}
    r = T.study_table(run).table.iloc[0]
    assert r["bound_Ns"] == 24.0 and r["fraction_of_bound"] == 12.0 / 24.0


def test_the_contact_columns_follow_their_definitions():
    # the foot rolls from 8 N s on; the pitch grows with the impulse (0.01 rad per N s)
    def contact(x):
        return {"first_roll_s": 0.2 if x >= 8.0 else math.nan, "max_foot_pitch_rad": 0.01 * x}

    _, row = searched(12.3, contact)
    got = T.contact_columns(row)
    tried = sorted(row.search.value(k) for k in row.records)
    assert got["first_foot_roll_Ns"] == min(x for x in tried if x >= 8.0)
    # the largest pitch among the recovered trials up to max_impulse_Ns (12.0)
    assert got["max_foot_pitch_rad"] == pytest.approx(0.01 * 12.0, abs=1e-15)
    _, never = searched(12.3, lambda x: {"first_roll_s": math.nan, "max_foot_pitch_rad": 0.0})
    assert math.isnan(T.contact_columns(never)["first_foot_roll_Ns"])
    _, lab_engine = searched(12.3)
    assert T.contact_columns(lab_engine) == {}


def test_a_grid_reads_its_rows_from_the_store_in_the_plans_order(tmp_path):
    st = S.from_dict(
        {
            "study": {"name": "g"},
            "disturbance": {"impulse_Ns": [5.0, 10.0, 20.0]},
            "controller": [{"name": "lqr"}],
        }
    )
    c = st.controllers[0]
    base = plan.base_desc(st, c, "fp")
    static, number = T.static_columns(st, c, paper_data())
    run = plan.StudyRun(st, grids=[plan.GridPart(static, number, base)])
    with Store(tmp_path) as store:
        for desc in plan.grid_descs(base, st):
            x = desc["disturbance"]["impulse_Ns"]
            store.put(record(case_key(desc), x < 15.0, "" if x < 15.0 else "cop"), desc)
        store.put({"key": "other", "status": "ok", "result": {}}, {"other": 1})
        res = T.study_table(run, store, chunk=2)
    t = res.table
    assert list(t["impulse_Ns"]) == [5.0, 10.0, 20.0]
    assert list(t["survived"]) == [True, True, False] and list(t["failure"]) == ["", "", "cop"]
    assert res.case_keys == list(t["case_key"]) and res.errors == 0
    assert list(t.columns[:3]) == ["study", "controller", "variant"]
    assert list(t.columns[-2:]) == ["error", "case_key"]


def test_an_imperfect_case_has_no_paper_number():
    st = S.from_dict(
        {
            **SEARCH,
            "imperfection": [{"name": "noisy", "sensing": {"noise_q_rad": 0.01}}],
        }
    )
    cols, number = T.static_columns(st, st.controllers[0], paper_data(), st.imperfections[0])
    assert math.isnan(number.value) and number.note == "the paper has no imperfect case"
    assert cols["imperfection"] == "noisy"
