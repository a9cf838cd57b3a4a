"""Writing a study's results: ``<out>/<study>/`` holds

* ``table.csv``: the tidy table, floats in shortest round-trip form (bit-for-bit
  comparable between runs);
* ``table.md``: the same table in Markdown (numbers to 6 significant digits), with
  the table's notes below it;
* ``table.tex``: the same in LaTeX (booktabs), on request (``[output] latex = true``
  or ``balance-lab run --latex``);
* ``manifest.json``: the resolved study, package versions, git commit, the code
  fingerprint of the cases, the executor, case counts and wall time;
* ``trajectories/*.csv``: time series of the trials, when the study keeps them;
* ``*.png``: the study's plots (:mod:`lab.reports.plots`).
"""

from __future__ import annotations

import json
import math
import platform
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd

from lab.analysis.robustness import ranking
from lab.core.paper import ROOT
from lab.engine.cases import package_versions
from lab.engine.table import TIMING_COLUMNS, StudyTable
from lab.reports import atomic, plots
from lab.reports.plots import slug

MANIFEST_PACKAGES = (
    "balance-lab",
    "casadi",
    "numpy",
    "scipy",
    "pandas",
    "control",
    "cvxpy",
    "osqp",
    "clarabel",
    "matplotlib",
    "tqdm",
    "tabulate",
    "dask",
    "distributed",
)


def git_state(root: Path = ROOT) -> dict:
    """``{"commit": sha or None, "dirty": [changed paths]}`` of the lab's repository."""

    def git(*args) -> str:
        cmd = ["git", "-C", str(root), *args]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=10, check=True).stdout

    try:
        sha = git("rev-parse", "HEAD").strip()
        status = git("status", "--porcelain").splitlines()
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": []}
    return {"commit": sha, "dirty": [line[3:] for line in status]}


def _fmt(v):
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.6g}"
    return v


def to_markdown(table: pd.DataFrame, notes: list[str] = ()) -> str:
    """``table`` in Markdown (numbers to 6 significant digits, NaN empty), ``notes``
    below it."""
    shown = table.map(_fmt)
    text = shown.to_markdown(index=False, disable_numparse=True)
    if notes:
        text += "\n\n" + "\n".join(f"Note: {n}" for n in notes)
    return text + "\n"


def to_latex(table: pd.DataFrame) -> str:
    from tabulate import tabulate

    shown = table.drop(columns=[c for c in ("case_key", "failure_detail") if c in table])
    shown = shown.map(_fmt)
    return (
        tabulate(
            shown.values.tolist(),
            headers=list(shown.columns),
            tablefmt="latex_booktabs",
            disable_numparse=True,
        )
        + "\n"
    )


def write_study(
    study, result: StudyTable, folder: Path, stats, store, latex: bool | None = None
) -> Path:
    """Write the table, its notes, the manifest, trajectories and plots of ``study``
    (a TOML or a Python study) from its ``result``; a plot that could not be drawn is
    named in the notes of ``table.md`` and the manifest."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    atomic.remove_stale(folder)  # temporary files of a writer killed mid-write
    table = result.table
    with atomic.replacing(folder / "table.csv") as tmp:
        table.to_csv(tmp, index=False)
    files = ["table.csv"]
    if study.output.trajectories:
        files += write_trajectories(result, folder / "trajectories", store)
    if "ranking" in study.output.plots:
        rank = ranking(table)
        with atomic.replacing(folder / "ranking.csv") as tmp:
            rank.to_csv(tmp, index=False)
        atomic.write_text(folder / "ranking.md", to_markdown(rank) + "\n")
        files += ["ranking.csv", "ranking.md"]
    drawn, failed = plots.make_plots(study, result, store, folder)
    files += [p.name for p in drawn]
    notes = [*result.notes, *failed]
    atomic.write_text(folder / "table.md", to_markdown(table, notes))
    files.append("table.md")
    if study.output.latex if latex is None else latex:
        atomic.write_text(folder / "table.tex", to_latex(table))
        files.append("table.tex")
    manifest = {
        "study": study.name,
        "title": study.title,
        "study_file": study.path,
        "resolved_study": study.as_dict(),
        "written_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "git": git_state(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "packages": package_versions(MANIFEST_PACKAGES),
        "code_fingerprint": stats.fingerprint,
        "executor": stats.executor,
        "store": stats.store,
        "session": {
            "wall_s": round(stats.wall_s, 3),
            "cases_computed": stats.computed,
            "cases_from_store": stats.from_store,
            "case_errors": stats.errors,
            "note": "one session may run several studies together; these counts and the "
            "wall time are the session's",
        },
        "rows": len(table),
        "columns": list(table.columns),
        "timing_columns": [c for c in TIMING_COLUMNS if c in table],
        "notes": notes,
        "files": files,
    }
    if result.kind == "python":  # its one case is not in a column: name it here
        manifest["cases"] = list(result.case_keys)
    atomic.write_text(folder / "manifest.json", json.dumps(manifest, indent=2, default=str) + "\n")
    return folder


def trajectory_name(result: StudyTable, row) -> str:
    """The file stem of a row's trajectory: controller, variant and impulse, or (a
    Python study's one row) the study."""
    if result.kind == "python":
        return slug(row["study"])
    return slug(row["controller"], row["variant"], f"{row['impulse_Ns']:g}Ns")


def write_trajectories(result: StudyTable, folder: Path, store) -> list[str]:
    """One CSV per row whose case kept its time series (named by
    :func:`trajectory_name`)."""
    table, out = result.table, []
    if "case_key" in table:
        keys = list(table["case_key"])
    else:  # one row, its case named by the result
        keys = list(result.case_keys[: len(table)])
    for (_, row), key in zip(table.iterrows(), keys):
        frame = store.trajectory(key) if key else None
        if frame is None:
            continue
        folder.mkdir(parents=True, exist_ok=True)
        name = trajectory_name(result, row) + ".csv"
        atomic.write_csv(folder / name, frame, index=False)
        out.append(f"trajectories/{name}")
    return out


def summary(result: StudyTable, max_rows: int = 12) -> pd.DataFrame:
    """A short view of a study's result for the terminal: a search's numbers, a short
    grid's rows or a long one's counts per controller, a Python study's one row as one
    line per quantity, an atlas's coverage."""
    table = result.table
    if result.kind == "atlas":
        return result.extra["coverage"]
    if result.kind == "python":
        shown = table.drop(columns=[c for c in ("study",) if c in table])
        if len(shown) > 1:  # a study of several cases: its rows
            return shown.head(max_rows)
        return shown.T.reset_index().set_axis(["quantity", "value"], axis=1)
    if result.kind == "search":
        cols = [
            "controller",
            "variant",
            *[c for c in ("imperfection", "seed") if c in table],
            "max_impulse_Ns",
            "paper_max_impulse_Ns",
            "first_failure",
            "monotone",
        ]
        if table["bound_Ns"].notna().any():
            cols += ["bound_Ns", "fraction_of_bound"]
        return table[cols]
    if len(table) <= max_rows:
        cols = ["controller", "variant", "impulse_Ns", "survived", "failure", "max_cop_m"]
        return table[[c for c in cols if c in table]]
    rows = []
    for (c, v), g in table.groupby(["controller", "variant"], sort=False):
        ok = g[g["survived"] == True]  # noqa: E712 - survived may hold NaN for errors
        bad = g[g["survived"] != True]  # noqa: E712
        rows.append(
            {
                "controller": c,
                "variant": v,
                "cases": len(g),
                "survived": len(ok),
                # |impulse|: a push from the front is negative
                "largest_survived_Ns": ok["impulse_Ns"].abs().max() if len(ok) else math.nan,
                "smallest_failed_Ns": bad["impulse_Ns"].abs().min() if len(bad) else math.nan,
            }
        )
    return pd.DataFrame(rows)
