"""Long sweeps in bounded memory: the driver keeps nothing per case, and the table
built from the store chunk by chunk is pandas' own ``from_records`` frame.

The sweeps here are canned (:class:`lab.cli.bench_memory.Canned`: every case is
answered by one real trial's record, with a copy of its trajectory blob), so that
they measure the driver, the store and the table, not the simulation."""

from __future__ import annotations

import gc
import hashlib
import math
import tracemalloc

import pandas as pd
import pytest

from lab.cli.bench_memory import STUDY, Canned
from lab.engine import study as S
from lab.engine import table as T
from lab.engine.cases import run_case
from lab.engine.plan import base_desc, grid_disturbances
from lab.run import run_studies


def _study(folder, n: int) -> S.Study:
    path = folder / f"memory-{n}.toml"
    path.write_text(STUDY.format(stop=round((n - 1) * 0.001, 3)))
    st = S.load(path)
    assert len(st.disturbance.impulse_Ns) == n
    return st


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    """One real trial (lqr, 0.005 N s): its result and compressed trajectory."""
    st = _study(tmp_path_factory.mktemp("rec"), 10)
    return run_case(
        {**base_desc(st, st.controllers[0], "x"), "disturbance": grid_disturbances(st)[5]}
    )


def _peak_MB(st: S.Study, out, record) -> float:
    gc.collect()
    tracemalloc.start()
    try:
        tables, stats = run_studies([st], out=out, executor=Canned(record), window=4, write=False)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert len(tables["memory"]) == stats.computed == len(st.disturbance.impulse_Ns)
    return peak / 2**20


def test_the_driver_memory_of_a_long_sweep_is_flat(tmp_path, record, monkeypatch):
    """Peak Python heap of a 2,000-case sweep against a 200-case one.  What must grow
    with the cases is the table the run returns (measured: ~0.36 kB a row: 22 float
    columns, a 64-character case key and the failure strings of each row) and its
    build, which holds the chunks' frames and their concatenation at once (twice the
    table, ~0.7 kB a row), and one 64-bit digest a case (~0.1 kB in a set): 0.83 kB a
    row measured, so 1.0 kB a row bounds the slope with ~20 % to spare.  The chunk is
    100 rows, so that both sweeps reach the chunk's own (constant) peak.  Before the
    driver was made flat it kept each case's row, record and description: this slope
    measured 5.1 kB a row on that code, which fails the bound by a factor 5."""
    monkeypatch.setattr(T, "TABLE_CHUNK", 100)
    _peak_MB(_study(tmp_path, 20), tmp_path / "warm", record)  # imports, caches
    small = _peak_MB(_study(tmp_path, 200), tmp_path / "small", record)
    large = _peak_MB(_study(tmp_path, 2000), tmp_path / "large", record)
    slope_kB = (large - small) * 1024 / 1800
    assert slope_kB < 1.0, f"peak {small:.2f} MB at 200 cases, {large:.2f} MB at 2,000"


def test_a_resumed_sweep_reads_every_case_from_the_store_and_gives_the_same_table(tmp_path, record):
    st = _study(tmp_path, 300)
    first, s1 = run_studies([st], out=tmp_path, executor=Canned(record), window=4, write=False)
    again, s2 = run_studies([st], out=tmp_path, executor=Canned(record), window=4, write=False)
    assert (s1.computed, s1.from_store) == (300, 0)
    assert (s2.computed, s2.from_store) == (0, 300)
    assert T.table_equal(first["memory"], again["memory"])
    assert list(first["memory"]["impulse_Ns"]) == list(st.disturbance.impulse_Ns)


def test_a_grid_table_in_chunks_equals_the_table_in_one_piece(tmp_path, record, monkeypatch):
    """The oracle is the table of one from_records call (a chunk larger than the grid,
    the way every grid table was built before chunking)."""
    st = _study(tmp_path, 50)
    whole, _ = run_studies([st], out=tmp_path, executor=Canned(record), window=4, write=False)
    monkeypatch.setattr(T, "TABLE_CHUNK", 7)  # 8 chunks, the last one short
    chunked, stats = run_studies([st], out=tmp_path, executor=Canned(record), window=4, write=False)
    assert stats.from_store == 50
    assert T.table_equal(whole["memory"], chunked["memory"], ignore=())
    pd.testing.assert_frame_equal(whole["memory"], chunked["memory"], check_exact=True)


def _records(n: int) -> list[dict]:
    """Rows whose columns change type between chunks of 3: all None in one chunk and
    floats in another, absent from some rows, bools with gaps, strings and None."""
    rows = []
    for i in range(n):
        r = {"i": i, "x": i * 0.1, "key": hashlib.sha256(str(i).encode()).hexdigest()}
        if i >= 3:
            r["late"] = None if i % 2 else float(i)  # all None in chunk 0 (absent), mixed later
        r["none_first"] = None if i < 3 else i * 1.5
        if i % 4:
            r["gappy_bool"] = bool(i % 3)
        r["text"] = None if i % 5 == 0 else f"t{i}"
        r["nan"] = math.nan if i % 2 else 1.0
        rows.append(r)
    return rows


@pytest.mark.parametrize("chunk", [1, 3, 4, 7, 100])
def test_records_frame_is_from_records_bit_for_bit(chunk):
    """The oracle is pandas' own inference over all the records at once."""
    rows = _records(11)
    want = pd.DataFrame.from_records(rows)
    got = T.records_frame(lambda: iter(rows), chunk)
    pd.testing.assert_frame_equal(got, want, check_exact=True)
    assert T.table_equal(got, want, ignore=())


@pytest.mark.parametrize("chunk", [2, 3, 100])
def test_records_frame_puts_the_columns_in_order(chunk):
    rows = _records(10)
    order = sorted
    want = pd.DataFrame.from_records(rows)
    want = want[order(list(want.columns))]
    got = T.records_frame(lambda: iter(rows), chunk, order=order)
    pd.testing.assert_frame_equal(got, want, check_exact=True)


def test_records_frame_of_no_records_is_an_empty_frame():
    assert T.records_frame(lambda: iter([]), 5).empty


def test_two_studies_sharing_a_grid_compute_and_count_each_case_once(tmp_path, record):
    """The driver keeps no record per case, only a digest of each key answered: a case
    asked by two studies runs once, and a resumed run counts it once from the store."""
    a = _study(tmp_path, 100)
    path = tmp_path / "twin.toml"
    path.write_text(STUDY.format(stop=0.099).replace('name = "memory"', 'name = "twin"'))
    b = S.load(path)
    tables, s1 = run_studies([a, b], out=tmp_path, executor=Canned(record), window=4, write=False)
    _, s2 = run_studies([a, b], out=tmp_path, executor=Canned(record), window=4, write=False)
    assert (s1.computed, s1.from_store) == (100, 0)
    assert (s2.computed, s2.from_store) == (0, 100)
    assert list(tables["memory"]["case_key"]) == list(tables["twin"]["case_key"])
