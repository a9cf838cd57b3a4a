"""The paper's published parameters and numbers (``data/paper.toml``): the one reader.

Every table, test and default that quotes the paper reads it through
:func:`paper_data`; nothing else opens the file.
"""

from __future__ import annotations

import copy
import functools
import math
import tomllib
from pathlib import Path

# The source tree, or site-packages when installed: lab/core/paper.py -> ./
ROOT = Path(__file__).resolve().parents[2]


def package_dir(resource: str, source: str) -> Path:
    """Where shipped files live: ``source`` (a folder of the source tree, such as
    ``data``) when the lab runs from its source tree, else ``resource`` of the installed
    packages, found with :mod:`importlib.resources`: ``"lab/data"`` (the wheel ships
    ``data/`` inside ``lab``) or ``"studies"``."""
    here = ROOT / source
    if (ROOT / "pyproject.toml").is_file() and here.is_dir():
        return here
    from importlib.resources import files

    package, _, sub = resource.partition("/")
    found = files(package)  # a regular package: a folder on disk
    return Path(str(found / sub if sub else found))


DATA_DIR = package_dir("lab/data", "data")
PAPER_FILE = DATA_DIR / "paper.toml"


@functools.cache
def _read(path: str) -> dict:
    with open(path, "rb") as f:
        return tomllib.load(f)


def paper_data(path: str | Path = PAPER_FILE) -> dict:
    """``data/paper.toml`` as a dict (a fresh copy: callers may change it)."""
    return copy.deepcopy(_read(str(path)))


def paper_max_impulse(key: str | None, data: dict | None = None) -> tuple[float, str]:
    """(the paper's largest survivable impulse [N s] or NaN, a note saying where from)."""
    data = paper_data() if data is None else data
    entry = data.get("max_impulse", {}).get(key or "", None)
    if entry is None:
        return math.nan, "not in the paper"
    return float(entry.get("value_Ns", math.nan)), str(entry.get("note", ""))
