"""Run studies and write what they found: the engine, then the reports.

:func:`run_studies` is ``lab.run_studies``: it loads each study once, runs them
together on the engine (:func:`lab.engine.runner.run_studies`, cases in
``out/cases.sqlite``), then writes each study's folder ``out/<study>/`` (table, plots,
manifest) from the tables and the store (:func:`lab.reports.export.write_study`).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import pandas as pd

from lab.engine import python_study as P
from lab.engine import runner
from lab.engine import study as S
from lab.engine.store import Store
from lab.reports import export


def run_studies(
    studies: Iterable[str | Path | S.Study | P.PythonStudy],
    *,
    out: str | Path = "results",
    write: bool = True,
    latex: bool | None = None,
    **engine,
) -> tuple[dict[str, pd.DataFrame], runner.RunStats]:
    """Run several studies together and (``write=True``) write their outputs under
    ``out/<study>/``.  ``engine`` keywords go to :func:`lab.engine.runner.run_studies`
    (``executor``, ``jobs``, ``scheduler``, ``progress``, ``retry_errors``, ``window``).
    Returns ``({study: table}, stats)``."""
    studies = [P.load_any(s) for s in studies]
    tables, stats = runner.run_studies(studies, out=out, **engine)
    if write:
        out = Path(out)
        with Store(out) as store:
            for s in studies:
                export.write_study(s, tables[s.name], out / s.name, stats, store, latex=latex)
    return tables, stats


def run_study(study: str | Path | S.Study, **kw) -> pd.DataFrame:
    """Run one study (a shipped name such as ``"paper-fig6"`` or ``"paper-fig15"``, a
    TOML path, or a loaded study), write its outputs, and return its tidy table.
    Keywords as :func:`run_studies`."""
    tables, _ = run_studies([study], **kw)
    return next(iter(tables.values()))


def run_atlas(study, *, out: str | Path = "results", write: bool = True, **engine):
    """Run an atlas study (``"atlas"``, or a TOML file with ``[study] kind = "atlas"``,
    :mod:`lab.engine.atlas`) and (``write=True``) write ``out/<study>/``
    (:mod:`lab.reports.atlas`).  Returns ``(table, coverage, stats)``."""
    from lab.engine import atlas
    from lab.reports import atlas as atlas_report

    spec = study if isinstance(study, atlas.AtlasSpec) else atlas.load(study)
    table, cover, stats = atlas.run_atlas(spec, out=out, **engine)
    if write:
        atlas_report.write_atlas(spec, table, cover, stats, Path(out) / spec.name)
    return table, cover, stats
