"""Run studies and write what they found: the engine, then the reports.

:func:`run_studies` is ``lab.run_studies``: it loads each study once (of any kind: a
TOML grid or search, a Python study, an atlas), runs them together in one session
(:func:`lab.engine.runner.execute`, cases in ``out/cases.sqlite``), then writes each
study's folder ``out/<study>/`` with its kind's writer (:data:`WRITERS`) from its
table and the store.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import pandas as pd

from lab.engine import runner
from lab.engine.store import Store
from lab.reports import atlas as atlas_report
from lab.reports import export

# study.kind -> the writer of its folder: (study, StudyTable, folder, stats, store, latex)
WRITERS = {
    "grid": export.write_study,
    "search": export.write_study,
    "python": export.write_study,
    "atlas": atlas_report.write_atlas,
}


def run_studies(
    studies: Iterable,
    *,
    out: str | Path = "results",
    write: bool = True,
    latex: bool | None = None,
    **engine,
) -> tuple[dict[str, pd.DataFrame], runner.RunStats]:
    """Run several studies together and (``write=True``) write their outputs under
    ``out/<study>/``.  A study is a loaded study, or the name or TOML path of one.
    ``engine`` keywords go to :func:`lab.engine.runner.execute` (``executor``,
    ``jobs``, ``scheduler``, ``progress``, ``retry_errors``, ``window``).  Returns
    ``({study: table}, stats)``; each table's notes are in ``table.attrs["notes"]``
    (and its folder's ``table.md``)."""
    results, stats = run_and_write(studies, out=out, write=write, latex=latex, **engine)
    tables = {}
    for name, res in results.items():
        tables[name] = res.table
        res.table.attrs["notes"] = list(res.notes)
    return tables, stats


def run_and_write(studies: Iterable, *, out="results", write=True, latex=None, **engine):
    """:func:`run_studies` returning ``({study: lab.engine.table.StudyTable}, stats)``."""
    studies = [runner.load(s) for s in studies]
    results, stats = runner.execute(studies, out=out, **engine)
    if write:
        out = Path(out)
        with Store(out) as store:
            for s in studies:
                WRITERS[s.kind](s, results[s.name], out / s.name, stats, store, latex=latex)
    return results, stats


def run_study(study, **kw) -> pd.DataFrame:
    """Run one study (a shipped name such as ``"paper-fig6"`` or ``"paper-fig15"``, a
    TOML path, or a loaded study), write its outputs, and return its tidy table.
    Keywords as :func:`run_studies`."""
    tables, _ = run_studies([study], **kw)
    return next(iter(tables.values()))


def run_atlas(study, *, out: str | Path = "results", write: bool = True, **engine):
    """Run an atlas study (``"atlas"``, or a TOML file with ``[study] kind = "atlas"``)
    as :func:`run_studies` does and return ``(table, coverage, stats)``."""
    results, stats = run_and_write([study], out=out, write=write, **engine)
    res = next(iter(results.values()))
    return res.table, res.extra["coverage"], stats
