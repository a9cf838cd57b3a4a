"""The tidy study table, built from stored results only: one row per (study,
controller, disturbance, model variant), unit-suffixed columns."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import pandas as pd

from lab.core.paper import paper_max_impulse
from lab.engine import study as S
from lab.engine.plan import (
    GridPart,
    PaperNumber,
    SearchRow,
    StudyRun,
    iter_grid_disturbances,
    model_label,
)
from lab.engine.store import Store, case_key

# Rows turned into a frame at a time: the table never holds more than this many rows
# as dicts (a long sweep's rows, all at once, would be ~2.5 kB each).
TABLE_CHUNK = 1000

# Measured wall times reported by sampled controllers, and what follows from them
# (overruns of the latency's budget, real time kept): they differ from run to run,
# so they are the only columns outside the bit-for-bit reproducibility guarantee.
TIMING_COLUMNS = (
    "solve_us_p50",
    "solve_us_p95",
    "solve_us_p99",
    "solve_us_max",
    "overruns",
    "realtime",
)
# The real-time columns (lab.sim.metrics.realtime_stats), in the tables of studies
# that declare [timing] only: the tables of the others keep their columns.
REALTIME_COLUMNS = ("period_us", "solve_us_p99", "overruns", "realtime")


@dataclass
class StudyTable:
    """What a study's run gives its reports: the tidy ``table`` and its ``notes``
    together, the stored cases behind it (``case_keys``: the rows' own, or a Python
    study's one case), the count of errored cases, the study's ``kind`` (as
    ``study.kind`` says it) and any further tables of that kind (the atlas's
    ``coverage``)."""

    table: pd.DataFrame
    notes: list[str] = field(default_factory=list)
    case_keys: list[str] = field(default_factory=list)
    errors: int = 0
    kind: str = ""
    extra: dict[str, pd.DataFrame] = field(default_factory=dict)


def static_columns(
    study: S.Study, c: S.ControllerSpec, paper: dict, imp: S.ImperfectionSpec | None = None
) -> tuple[dict, PaperNumber]:
    """The columns every row of ``c`` (with ``imp``) shares, and the paper's number."""
    number = PaperNumber(*paper_max_impulse(c.paper, paper))
    d = study.disturbance
    cols = {
        "study": study.name,
        "controller": c.name,
        "variant": c.variant,
        "model": model_label(study.model),
        "disturbance": d.kind,
        "push_link": d.link,
        "push_at_frac": d.at_frac,
        "push_time_s": d.t_s,
    }
    if study.worlds:  # the world of the row: its engine and the verdict that judged it
        cols["engine"], cols["criterion"] = c.world.engine, c.world.criterion
    if imp is not None:
        cols["imperfection"] = imp.name
        cols["seed"] = math.nan if imp.seed is None else imp.seed
        if imp.sensing or imp.actuation or imp.plant:
            # the paper's numbers are for the ideal case only
            number = PaperNumber(math.nan, "the paper has no imperfect case")
    return cols, number


def _metric_columns(rec: dict | None, timing: bool = True) -> dict:
    if rec is None:
        return {}
    if rec["status"] != "ok":
        return {"survived": False, "error": (rec.get("error") or "").splitlines()[0]}
    res = rec["result"]
    if not timing:
        res = {k: v for k, v in res.items() if k not in REALTIME_COLUMNS}
    return {**res, "error": ""}


def study_table(r: StudyRun, store: Store | None = None, chunk: int | None = None) -> StudyTable:
    """The table of ``r`` and its notes: a search's rows from its records, a grid's
    rows from the results in ``store`` (its cases regenerated from the plan, read
    ``chunk`` rows at a time, so a long grid is never held whole as records or dicts)."""
    st = r.study
    notes = list(r.notes)
    bound_Ns = math.nan
    if r.bound is not None and r.bound.get("status") == "ok":
        res = r.bound["result"]
        bound_Ns = float(res["bound_Ns"])
        notes.append(
            f"bound_Ns: lab.recoverability_bound with the study's model, push point and "
            f"failure criteria (status {res.get('bound_status', '')!r})"
        )
        if not res.get("bound_success", True):
            notes.append("bound_Ns: the bound's solver did not report success; read with care")
    elif r.bound is not None and r.bound.get("status") == "error":
        first = (r.bound.get("error") or "").splitlines()[0]
        notes.append(f"bound_Ns is NaN: lab.recoverability_bound failed: {first}")
    errors = [0]
    if st.search is not None:
        df = pd.DataFrame.from_records([_search_row(st, row, bound_Ns) for row in r.searches])
        errors[0] = sum(len(row.search.errors) for row in r.searches)
    else:
        if r.grids and store is None:
            raise ValueError("study_table: store = None, but a grid's rows are read from the store")

        def records() -> Iterator[dict]:
            errors[0] = 0
            for part, row, rec in _grid_rows(r, store):
                if rec is not None and rec["status"] != "ok":
                    errors[0] += 1
                yield _grid_row(st, part, row, rec, bound_Ns)

        df = records_frame(records, chunk or TABLE_CHUNK, order=_column_order)
    order = _column_order(df.columns)
    if list(df.columns) != order:  # a grid's frame is in order already
        df = df[order]
    keys = [k for k in df["case_key"] if k] if "case_key" in df else []
    return StudyTable(df, notes, keys, errors[0], st.kind)


def _grid_rows(r: StudyRun, store: Store) -> Iterator[tuple[GridPart, dict, dict | None]]:
    """(part, row, stored record) of every grid case, in the plan's order."""
    magnitude = ("impulse_Ns", "force_N", "duration_s")
    for part in r.grids:
        for dist in iter_grid_disturbances(r.study):
            row = {**part.static, **{k: v for k, v in dist.items() if k in magnitude}}
            row["push_link"], row["push_at_frac"] = dist["link"], dist["at_frac"]
            yield part, row, store.get(case_key({**part.base, "disturbance": dist}))


def _search_row(st: S.Study, row: SearchRow, bound_Ns: float) -> dict:
    out = dict(row.static)
    search = row.search
    out.update(search.summary())
    at_max = row.records.get(search.lo) if search.lo is not None else None
    at_fail = row.records.get(search.hi) if search.hi is not None else None
    fail_metrics = _metric_columns(at_fail)
    out["first_failure"] = fail_metrics.get("failure", "")
    out["first_failure_time_s"] = fail_metrics.get("failure_time_s", math.nan)
    out["first_failure_detail"] = fail_metrics.get("failure_detail", "")
    errs = [e.splitlines()[0] for e in search.errors.values()]
    out["error"] = errs[0] if errs else ""
    out["paper_max_impulse_Ns"] = row.paper.value
    out["paper_note"] = row.paper.note
    out["diff_from_paper_Ns"] = out["max_impulse_Ns"] - row.paper.value
    out["bound_Ns"] = bound_Ns
    out["fraction_of_bound"] = out["max_impulse_Ns"] / bound_Ns
    m = _metric_columns(at_max, st.timing is not None)
    if st.timing is not None:
        out["latency"] = _latency_label(st.timing.latency)
    for drop in ("survived", "failure", "failure_time_s", "failure_detail", "error"):
        m.pop(drop, None)
    out.update(m)
    out.update(contact_columns(row))
    out["case_key"] = at_max["key"] if at_max else ""
    return out


def contact_columns(row: SearchRow) -> dict:
    """A search's contact columns, where its trials recorded the foot's contact (an
    engine with a foot body; none for the lab's engine): ``first_foot_roll_Ns``, the
    smallest impulse tried whose trial rolled the foot (``first_roll_s`` not NaN; NaN
    if none did), and ``max_foot_pitch_rad``, the largest foot pitch among the
    recovered trials up to ``max_impulse_Ns``."""
    tried = sorted(
        (
            (row.search.value(k), rec["result"])
            for k, rec in row.records.items()
            if rec["status"] == "ok" and "first_roll_s" in rec["result"]
        ),
        key=lambda pair: pair[0],
    )
    if not tried:
        return {}
    rolled = [x for x, res in tried if not math.isnan(res["first_roll_s"])]
    lo = row.search.lo
    top = row.search.value(lo) if lo is not None else -math.inf
    pitches = [
        res["max_foot_pitch_rad"] for x, res in tried if res["survived"] and x <= top
    ]
    return {
        "first_foot_roll_Ns": rolled[0] if rolled else math.nan,
        "max_foot_pitch_rad": max(pitches) if pitches else math.nan,
    }


def _grid_row(st: S.Study, part: GridPart, row: dict, rec: dict | None, bound_Ns: float) -> dict:
    out = dict(row)
    out.update(
        {
            "impulse_Ns": out.get("impulse_Ns", math.nan)
            if st.disturbance.kind == "impulse"
            else out["force_N"] * out["duration_s"],
        }
    )
    out.update(_metric_columns(rec, st.timing is not None))
    if st.timing is not None:
        out["latency"] = _latency_label(st.timing.latency)
    out["paper_max_impulse_Ns"] = part.paper.value
    out["paper_note"] = part.paper.note
    out["bound_Ns"] = bound_Ns
    out["fraction_of_bound"] = out["impulse_Ns"] / bound_Ns
    out["case_key"] = rec["key"] if rec else ""
    return out


def records_frame(
    records: Callable[[], Iterator[dict]],
    chunk: int = TABLE_CHUNK,
    order: Callable[[list[str]], list[str]] | None = None,
) -> pd.DataFrame:
    """``pd.DataFrame.from_records(list(records()))`` (its columns then put in
    ``order(columns)``), the same frame bit for bit, built ``chunk`` records at a time
    so that the records are never all held as dicts.

    pandas infers each column's dtype from that column's values alone (the records'
    missing keys are NaN).  Where every chunk has the same columns with the same
    dtypes, their concatenation is the whole frame (peak: the chunks' frames and the
    result, twice the table).  Otherwise each column is concatenated alone, and a
    column whose dtype differs between chunks (all None in one, absent from another)
    is inferred again from all its values: a second call of ``records()``, one
    column kept."""
    frames, raw = [], []
    it = records()
    while part := list(itertools.islice(it, chunk)):
        # A copy: the frame's string columns are views of the 2-D object array that
        # from_records fills, which keeps every value of the chunk alive (~1 kB a row).
        f = pd.DataFrame.from_records(part).copy(deep=True)
        del part
        raw.append(list(f.columns))
        frames.append(f if order is None else f[order(list(f.columns))])
    if not frames:
        return pd.DataFrame.from_records([])
    first = frames[0]
    if all(
        list(f.columns) == list(first.columns) and f.dtypes.equals(first.dtypes) for f in frames
    ):
        if len(frames) == 1:
            return first
        del first
        return pd.concat(_drain(frames), ignore_index=True)
    del first
    columns = list(dict.fromkeys(c for cols in raw for c in cols))
    redo = {
        c
        for c in columns
        if not all(c in f.columns and f[c].dtype == frames[0][c].dtype for f in frames)
    }
    parts: dict[str, pd.Series] = {}
    for c in columns:
        if c not in redo:
            parts[c] = pd.concat([f[c] for f in frames], ignore_index=True)
    del frames
    if redo:
        again = pd.DataFrame.from_records(
            [{c: v for c, v in rec.items() if c in redo} for rec in records()]
        )
        for c in redo:
            parts[c] = again[c]
        del again
    df = pd.DataFrame({c: parts.pop(c) for c in columns})
    return df if order is None else df[order(columns)]


def _drain(frames: list) -> Iterator:
    """The frames of ``frames``, emptying the list (so that the caller holds none)."""
    while frames:
        yield frames.pop(0)


def _latency_label(latency) -> str:
    """The declared latency as a table cell: its name, or seconds."""
    return latency if isinstance(latency, str) else f"{latency:g} s"


_FIRST = [
    "study",
    "controller",
    "variant",
    "imperfection",
    "seed",
    "latency",
    "model",
    "disturbance",
    "push_link",
    "push_at_frac",
    "push_time_s",
    "impulse_Ns",
    "force_N",
    "duration_s",
    "max_impulse_Ns",
    "first_failure_Ns",
    "paper_max_impulse_Ns",
    "paper_note",
    "diff_from_paper_Ns",
    "bound_Ns",
    "fraction_of_bound",
    "survived",
    "failure",
    "failure_time_s",
    "failure_detail",
    "first_failure",
    "first_failure_time_s",
    "first_failure_detail",
    "resolution_Ns",
    "low_Ns",
    "high_Ns",
    "outcome",
    "monotone",
    "non_monotone_Ns",
    "cases_run",
    "probe_errors",
]


def _column_order(cols) -> list[str]:
    cols = list(cols)
    first = [c for c in _FIRST if c in cols]
    last = [c for c in ("error", "case_key") if c in cols]
    return first + [c for c in cols if c not in first and c not in last] + last


def table_equal(a: pd.DataFrame, b: pd.DataFrame, ignore=TIMING_COLUMNS) -> bool:
    """Bit-for-bit equality of two study tables (NaN equals NaN), except ``ignore``."""
    cols_a = [c for c in a.columns if c not in ignore]
    cols_b = [c for c in b.columns if c not in ignore]
    return cols_a == cols_b and a[cols_a].equals(b[cols_b])
