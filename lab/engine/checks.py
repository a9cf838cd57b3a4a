"""Reading TOML tables with every mistake collected: the machinery of the study loaders.

:class:`Errors` keeps every mistake of one file, one line each, each naming the file
and the key; :class:`Table` reads one table, records a bad value (and goes on with
the default, so the rest of the file is still checked) and names unknown keys with
the allowed ones.  Every study loader (:mod:`lab.engine.sections`,
:mod:`lab.engine.atlas`) reads its file with these two.
"""

from __future__ import annotations

import math
from typing import Any

from lab.engine.spec import Params, freeze


class Errors:
    """Every mistake of one study file, collected so that one ``ValueError`` lists
    them all (one line each, each naming the file and the key)."""

    def __init__(self, file: str):
        self.file = file
        self.lines: list[str] = []
        self.failed: set[str] = set()  # sections with at least one mistake

    def add(self, message: str) -> None:
        line = " ".join(str(message).split())  # one line, whatever the message held
        if not line.startswith(self.file):
            line = f"{self.file}: {line}"
        if line not in self.lines:
            self.lines.append(line)

    def section(self, name: str, fn, *args, fallback=None):
        """``fn(*args)``, or ``fallback`` when it stops at a mistake; either way, every
        mistake it found is kept and the section is marked as failed."""
        n = len(self.lines)
        try:
            value = fn(*args)
        except ValueError as err:
            self.add(str(err))
            value = fallback
        if len(self.lines) > n:
            self.failed.add(name)
        return value

    def ok(self, *names: str) -> bool:
        return not self.failed & set(names)

    def raise_if_any(self) -> None:
        if len(self.lines) == 1:
            raise ValueError(self.lines[0])
        if self.lines:
            raise ValueError(
                f"{self.file}: {len(self.lines)} mistakes, one per line:\n" + "\n".join(self.lines)
            )


class Table:
    """Reads one TOML table, remembering which keys were used, for error messages.

    A bad value is recorded in ``errors`` (when given) and the default is used, so
    that the rest of the file is still checked; without ``errors`` it is raised."""

    def __init__(self, data: Any, where: str, file: str, errors: Errors | None = None):
        if not isinstance(data, dict):
            raise ValueError(
                f"{file}: {where.strip() or 'the study'} must be a table, got {data!r}"
            )
        self.data, self.where, self.file = data, where, file
        self.errors = errors
        self.used: set[str] = set()

    def err(self, key: str, msg: str) -> ValueError:
        return ValueError(f"{self.file}: {self.where}{key} {msg}")

    def bad(self, key: str, msg: str) -> None:
        """Record a mistake at ``key`` (raise it when no error list is kept)."""
        if self.errors is None:
            raise self.err(key, msg)
        self.errors.add(str(self.err(key, msg)))

    def _key(self, key):
        return f"{self.where}{key}"

    def get(self, key, default=None, kind=None):
        self.used.add(key)
        if key not in self.data:
            return default
        v = self.data[key]
        if kind is not None and not is_kind(v, kind):
            self.bad(key, f"= {v!r} is not allowed: it must be {kind_name(kind)}")
            return default
        return v

    def number(self, key, default, *, positive=False, nonneg=False, integer=False):
        v = self.get(key, default, int if integer else float)
        if v is None:
            return None
        v = int(v) if integer else float(v)
        if not math.isfinite(v):
            self.bad(key, f"= {v!r} is not allowed: it must be finite")
        elif positive and not v > 0:
            self.bad(key, f"= {v!r} is not allowed: it must be > 0")
        elif nonneg and not v >= 0:
            self.bad(key, f"= {v!r} is not allowed: it must be >= 0")
        else:
            return v
        return default

    def choice(self, key, default, choices):
        v = self.get(key, default, str)
        if v not in choices:
            self.bad(key, f"= {v!r} is not allowed: choose one of {', '.join(choices)}")
            return default
        return v

    def finish(self) -> None:
        unknown = [k for k in self.data if k not in self.used]
        if unknown:
            allowed = ", ".join(sorted(self.used))
            message = (
                f"{self.file}: unknown key {self._key(unknown[0])}"
                + (f" (and {', '.join(unknown[1:])})" if unknown[1:] else "")
                + f"; allowed in {self.where.rstrip('.').strip() or 'the top level'}: {allowed}"
            )
            if self.errors is None:
                raise ValueError(message)
            self.errors.add(message)

    def table(self, key: str, where: str) -> Table:
        """The sub-table ``key`` (``{}`` when absent) as a ``Table`` sharing the errors."""
        return Table(self.get(key, {}), where, self.file, self.errors)


def is_kind(v, kind) -> bool:
    if kind is float:
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if kind is int:
        return isinstance(v, int) and not isinstance(v, bool)
    return isinstance(v, kind)


def kind_name(kind) -> str:
    return {
        float: "a number",
        int: "an integer",
        str: "a string",
        bool: "true or false",
        list: "a list",
        dict: "a table",
    }.get(kind, getattr(kind, "__name__", str(kind)))


# A grid longer than this is a mistake (a step too small), not a study: each point
# is a simulated trial per controller, and 100,000 of them is about a day of work.
MAX_GRID_POINTS = 100_000


def magnitudes(t: Table, key: str) -> tuple[float, ...]:
    """A list of numbers, or ``{start, stop, step}`` with ``stop`` included."""
    v = t.get(key, [])
    if isinstance(v, dict):
        g = Table(v, f"{t.where}{key}.", t.file)
        start = g.number("start", None)
        stop = g.number("stop", None)
        step = g.number("step", None, positive=True)
        g.finish()
        if start is None or stop is None or step is None:
            raise t.err(key, "must give start, stop and step")
        n = round((stop - start) / step)
        if n < 0 or abs(start + n * step - stop) > 1e-9 * max(1.0, abs(stop)):
            raise t.err(
                key,
                f"= {v!r} is not allowed: (stop - start) must be a whole number >= 0 of steps",
            )
        if n + 1 > MAX_GRID_POINTS:
            raise t.err(key, f"= {v!r} is not allowed: {n + 1} points, at most {MAX_GRID_POINTS}")
        return tuple(round(start + i * step, 12) for i in range(n + 1))
    if not isinstance(v, list) or not all(is_kind(x, float) for x in v):
        raise t.err(key, f"= {v!r} is not allowed: give a list of numbers or {{start, stop, step}}")
    if len(v) > MAX_GRID_POINTS:
        raise t.err(key, f"has {len(v)} values, which is not allowed: at most {MAX_GRID_POINTS}")
    out = tuple(float(x) for x in v)
    if not all(math.isfinite(x) for x in out):
        raise t.err(key, f"= {v!r} is not allowed: every value must be finite")
    return out


def table_params(t: Table, key: str) -> Params:
    v = t.get(key, {})
    if not isinstance(v, dict):
        t.bad(key, f"= {v!r} is not allowed: it must be a table of parameters")
        return ()
    return freeze(v)
