"""``balance-lab compare-results A B``: are two results folders the same, bit for bit?

Every study folder with a ``table.csv`` in both ``A`` and ``B`` is compared cell by
cell as written (NaN equals NaN), except the measured columns of
:data:`lab.engine.table.TIMING_COLUMNS`, which differ from run to run by nature, and
``case_key``, which hashes the code fingerprint and so changes with any edit.  This
is the check behind "a refactor keeps results bit for bit": keep the results of the
shipped studies before a structural change, run them again after it, compare.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from lab.engine.table import TIMING_COLUMNS

IGNORED = (*TIMING_COLUMNS, "case_key")


def compare_folders(a: str | Path, b: str | Path) -> dict[str, str]:
    """``{study: "same" | what differs | "only in A" | "only in B"}``."""
    a, b = Path(a), Path(b)
    for folder in (a, b):
        if not folder.is_dir():
            raise ValueError(f"results folder {str(folder)!r} does not exist")
    names_a = {p.parent.name for p in a.glob("*/table.csv")}
    names_b = {p.parent.name for p in b.glob("*/table.csv")}
    out = {}
    for name in sorted(names_a | names_b):
        if name not in names_b:
            out[name] = "only in A"
            continue
        if name not in names_a:
            out[name] = "only in B"
            continue
        ta = pd.read_csv(a / name / "table.csv", dtype=str, keep_default_na=False)
        tb = pd.read_csv(b / name / "table.csv", dtype=str, keep_default_na=False)
        out[name] = _difference(ta, tb)
    return out


def _difference(ta: pd.DataFrame, tb: pd.DataFrame) -> str:
    """The cells are compared as the text written to ``table.csv``: bit for bit."""
    cols_a = [c for c in ta.columns if c not in IGNORED]
    cols_b = [c for c in tb.columns if c not in IGNORED]
    if cols_a != cols_b:
        return f"columns differ: {sorted(set(cols_a) ^ set(cols_b)) or 'order'}"
    if len(ta) != len(tb):
        return f"rows differ: {len(ta)} against {len(tb)}"
    diff = [c for c in cols_a if not ta[c].equals(tb[c])]
    return "same" if not diff else f"values differ in {', '.join(diff)}"


def _cli(args) -> int:
    result = compare_folders(args.a, args.b)
    if not result:
        raise ValueError(f"no study folder with a table.csv in {args.a!r} or {args.b!r}")
    width = max(len(n) for n in result)
    for name, verdict in result.items():
        print(f"{name:<{width}}  {verdict}")
    same = sum(v == "same" for v in result.values())
    print(f"{same} of {len(result)} studies the same (ignoring {', '.join(IGNORED)})")
    return 0 if same == len(result) else 1


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "compare-results",
        help="compare two results folders' table.csv files bit for bit (timing aside)",
        description=__doc__,
    )
    p.add_argument("a", metavar="A", help="a results folder (e.g. results-before)")
    p.add_argument("b", metavar="B", help="another results folder")
    p.set_defaults(func=_cli)
