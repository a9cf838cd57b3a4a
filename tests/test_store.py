"""The SQLite case store: keys, round trips, WAL, reading while a run writes."""

from __future__ import annotations

import math
import sqlite3

import numpy as np
import pandas as pd
import pytest

from lab.engine.store import (
    Store,
    bytes_to_frame,
    canonical_json,
    case_key,
    frame_to_bytes,
    read_cases,
)

DESC = {
    "kind": "trial",
    "controller": {"name": "lqr", "params": {}},
    "disturbance": {"kind": "impulse", "impulse_Ns": 8.5},
}


def record(key, **kw):
    rec = {
        "key": key,
        "status": "ok",
        "result": {"survived": True, "max_cop_m": 0.1 + 0.2, "settle_time_s": math.nan},
        "error": None,
        "trajectory": None,
        "wall_s": 0.05,
        "worker": "here:1",
    }
    rec.update(kw)
    return rec


def test_canonical_json_is_sorted_and_compact():
    # Hand-written oracle: sorted keys, no spaces, shortest round-trip floats.
    assert canonical_json({"b": 1, "a": [0.1, 2.0]}) == '{"a":[0.1,2.0],"b":1}'


def test_case_key_ignores_key_order_and_sees_every_value():
    a = {"x": 1.0, "y": {"p": 2, "q": [1, 2]}}
    b = {"y": {"q": [1, 2], "p": 2}, "x": 1.0}
    assert case_key(a) == case_key(b)
    assert case_key(a) != case_key({**a, "x": 1.0000000000000002})  # one ulp apart
    assert len(case_key(a)) == 64


def test_put_get_round_trip_is_exact(tmp_path):
    with Store(tmp_path) as st:
        key = case_key(DESC)
        st.put(record(key), DESC)
        got = st.get(key)
    assert got["status"] == "ok"
    assert got["result"]["max_cop_m"] == 0.1 + 0.2  # bit for bit, not approximately
    assert math.isnan(got["result"]["settle_time_s"])
    assert got["result"]["survived"] is True


def test_wal_mode_and_persistence(tmp_path):
    with Store(tmp_path) as st:
        st.put(record("k1"), DESC)
    con = sqlite3.connect(tmp_path / "cases.sqlite")
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    con.close()
    with Store(tmp_path) as st:  # a new process would open it the same way
        assert st.get("k1") is not None
        assert st.get("missing") is None


def test_reader_sees_committed_cases_while_a_writer_is_mid_transaction(tmp_path):
    with Store(tmp_path) as st:
        st.put(record("k1"), DESC)
        st.link("demo", "k1", "trial", "lqr", "default")
        st.commit()
        # An open, uncommitted write: WAL readers neither block nor see it.
        st.con.execute("INSERT INTO cases (key, description, status) VALUES ('k2', '{}', 'ok')")
        df = read_cases(tmp_path, study="demo")
        assert list(df["key"]) == ["k1"]
        assert df["case.disturbance.impulse_Ns"].iloc[0] == 8.5
        assert df["controller"].iloc[0] == "lqr"
        st.con.rollback()
    assert len(read_cases(tmp_path)) == 1


def test_errors_are_stored_with_their_text_and_can_be_forgotten(tmp_path):
    with Store(tmp_path) as st:
        st.put(record("bad", status="error", result=None, error="ValueError: boom"), DESC)
        st.put(record("good"), DESC)
        assert st.get("bad")["error"] == "ValueError: boom"
        assert st.forget_errors() == 1
        assert st.keys() == {"good"}


def test_trajectory_blob_round_trip(tmp_path):
    frame = pd.DataFrame({"t_s": np.linspace(0, 1, 11), "q0_rad": np.sin(np.arange(11.0))})
    assert bytes_to_frame(frame_to_bytes(frame)).equals(frame)
    with Store(tmp_path) as st:
        st.put(record("k", trajectory=frame_to_bytes(frame)), DESC)
        assert st.trajectory("k").equals(frame)
        assert st.get("k")["has_trajectory"]


def test_read_cases_without_a_store_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="no case store"):
        read_cases(tmp_path / "nowhere")


# --- a damaged, newer or locked store ---------------------------------------------------


def _store_with_cases(folder, n=50):
    with Store(folder) as st:
        for i in range(n):
            st.put(record(f"k{i}", trajectory=bytes(range(256)) * 20), DESC)
        st.con.execute("PRAGMA wal_checkpoint(TRUNCATE)")  # every page in the main file
    return folder / "cases.sqlite"


def _aside(folder, reason):
    return sorted(folder.glob(f"cases.{reason}-*.sqlite"))


@pytest.mark.parametrize(
    "damage",
    [
        pytest.param(lambda p: p.write_bytes(b"not a database, only words " * 100), id="garbage"),
        pytest.param(lambda p: p.write_bytes(p.read_bytes()[:10_000]), id="truncated"),
        pytest.param(lambda p: p.write_bytes(b"\0" * 4096 + p.read_bytes()[4096:]), id="zeroed"),
    ],
)
def test_a_damaged_store_is_kept_aside_and_a_new_one_started(tmp_path, damage, capsys):
    path = _store_with_cases(tmp_path)
    damage(path)
    original = path.read_bytes()
    with Store(tmp_path) as st:
        assert st.keys() == set()  # a new, empty store
        st.put(record("fresh"), DESC)
        assert st.get("fresh") is not None
    (aside,) = _aside(tmp_path, "damaged")
    assert aside.read_bytes() == original  # kept, byte for byte
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "damaged" in err and aside.name in err  # one line
    with Store(tmp_path) as st:  # the new store is a good one
        assert st.notice == "" and st.keys() == {"fresh"}


def test_a_store_from_a_newer_lab_is_kept_aside(tmp_path, capsys):
    path = _store_with_cases(tmp_path, n=1)
    con = sqlite3.connect(path)
    con.execute("PRAGMA user_version = 99")
    con.commit()
    con.close()
    with Store(tmp_path) as st:
        assert "newer" in st.notice and "99" in st.notice
        assert st.keys() == set()
    (aside,) = _aside(tmp_path, "newer-schema")
    con = sqlite3.connect(aside)
    assert con.execute("SELECT count(*) FROM cases").fetchone()[0] == 1  # intact
    con.close()
    assert "newer" in capsys.readouterr().err


def test_an_old_store_without_a_version_is_read_as_it_is(tmp_path):
    path = _store_with_cases(tmp_path, n=3)
    con = sqlite3.connect(path)
    con.execute("PRAGMA user_version = 0")  # what stores before SCHEMA_VERSION have
    con.commit()
    con.close()
    with Store(tmp_path) as st:
        assert st.notice == "" and len(st.keys()) == 3


def test_a_locked_store_is_a_clear_error_and_is_not_moved(tmp_path):
    path = tmp_path / "cases.sqlite"
    holder = sqlite3.connect(path, isolation_level=None)
    holder.execute("CREATE TABLE t (x)")  # a rollback-journal database ...
    holder.execute("BEGIN EXCLUSIVE")  # ... held exclusively by another connection
    try:
        with pytest.raises(ValueError, match="locked by another process"):
            Store(tmp_path, timeout_s=0.2)  # 0.2 s: enough to see the lock is held
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    assert path.exists() and not list(tmp_path.glob("cases.*-*.sqlite"))


def test_a_write_blocked_too_long_is_a_clear_error_and_keeps_the_cases(tmp_path):
    with Store(tmp_path, timeout_s=0.2) as st:
        st.put(record("k1"), DESC)
        other = sqlite3.connect(tmp_path / "cases.sqlite", isolation_level=None)
        other.execute("BEGIN IMMEDIATE")  # another process mid-write, for too long
        try:
            with pytest.raises(ValueError, match="stayed locked.*run again to resume"):
                st.put(record("k2"), DESC)
        finally:
            other.execute("ROLLBACK")
            other.close()
    assert set(read_cases(tmp_path)["key"]) == {"k1"}


def test_read_cases_of_a_damaged_store_is_a_clear_error(tmp_path):
    (tmp_path / "cases.sqlite").write_bytes(b"garbage" * 1000)
    with pytest.raises(ValueError, match="cases.sqlite"):
        read_cases(tmp_path)
