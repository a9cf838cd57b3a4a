"""The case store: one SQLite file per results folder (``<out>/cases.sqlite``).

Every finished case (a simulated trial, or a bound computation) is one row, keyed by
the SHA-256 of its canonical JSON description (:func:`case_key`), written by the
driving process as soon as the result arrives and committed at once.  The database
runs in WAL mode, so a killed run (even SIGKILL) loses at most the cases still being
computed, and readers (:func:`read_cases`, e.g. from a notebook) see the finished
cases while a run is still writing.

Cases are shared between studies: a bisection probe of ``paper-fig6`` at 20.0 N s
and the same trial in another study are one row.  ``study_cases`` records which
study asked for which case, and as what (``trial``, ``probe``, ``bound``).

A damaged store (a truncated or garbage file, one that fails SQLite's own check) and
one written by a newer lab (``PRAGMA user_version`` above :data:`SCHEMA_VERSION`) are
kept aside, renamed ``cases.<reason>-<time>.sqlite``, and a new store is started, with
a one-line notice on stderr (:attr:`Store.notice`): its cases are computed again, and
the old file is there to inspect.  A store locked by another process beyond the busy
timeout is a ``ValueError`` saying so; it is never moved.  Two runs on one folder
share the store: SQLite serializes their commits, and a case both compute is one row.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import sqlite3
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

STORE_NAME = "cases.sqlite"
# The layout of the tables below; a store of a higher version is a newer lab's, not
# readable here.  Stores written before the version was recorded have 0 (= 1).
SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS cases (
    key TEXT PRIMARY KEY,
    description TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('ok', 'error')),
    result TEXT,
    error TEXT,
    trajectory BLOB,
    wall_s REAL,
    worker TEXT,
    finished_at REAL
);
CREATE TABLE IF NOT EXISTS study_cases (
    study TEXT NOT NULL,
    key TEXT NOT NULL,
    role TEXT NOT NULL,
    controller TEXT NOT NULL,
    variant TEXT NOT NULL,
    PRIMARY KEY (study, key, role, controller, variant)
);
CREATE TABLE IF NOT EXISTS runs (
    run_id INTEGER PRIMARY KEY AUTOINCREMENT,
    study TEXT NOT NULL,
    resolved TEXT NOT NULL,
    started_at REAL NOT NULL,
    finished_at REAL,
    wall_s REAL,
    status TEXT
);
"""


def canonical_json(obj) -> str:
    """JSON with sorted keys and no spaces; floats in shortest round-trip form, so
    equal descriptions give equal text on every machine."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True)


def case_key(description: dict) -> str:
    """SHA-256 (hex) of the canonical JSON of a case description."""
    return hashlib.sha256(canonical_json(description).encode()).hexdigest()


def frame_to_bytes(frame: pd.DataFrame) -> bytes:
    """A trajectory frame (numeric columns) as compressed ``.npz`` bytes."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **{c: frame[c].to_numpy() for c in frame.columns})
    return buf.getvalue()


def bytes_to_frame(blob: bytes) -> pd.DataFrame:
    with np.load(io.BytesIO(blob)) as z:
        return pd.DataFrame({k: z[k] for k in z.files})


def _writes(method):
    """A write that finds the store locked beyond the busy timeout (another process
    holding a long write) ends in a ``ValueError`` saying so, not an ``OperationalError``;
    every case committed before it is kept."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except sqlite3.OperationalError as err:
            if "locked" not in str(err) and "busy" not in str(err):
                raise
            raise ValueError(
                f"the case store {self.path} stayed locked by another process for "
                f"{self.timeout_s:g} s ({err}); the cases finished so far are kept: run "
                "again to resume"
            ) from None

    return wrapper


class _Unusable(Exception):
    """The store file cannot be used as it is: ``reason`` is the file-name tag."""

    def __init__(self, reason: str, detail: str):
        super().__init__(detail)
        self.reason = reason


class Store:
    """Read-write access for the driving process (one connection, one thread).

    ``timeout_s`` is how long a write waits for another process's write to finish."""

    def __init__(self, folder: str | Path, *, timeout_s: float = 30.0):
        folder = Path(folder)
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ValueError(f"results folder {str(folder)!r} cannot be created: {err}") from None
        self.path = folder / STORE_NAME
        self.timeout_s = timeout_s
        self.notice = ""  # set when a damaged or newer store was kept aside
        self.kept_aside: Path | None = None
        try:
            self.con = self._open()
        except _Unusable as why:
            self.kept_aside = _keep_aside(self.path, why.reason)
            self.notice = (
                f"the case store {self.path} {why}: kept it as "
                f"{self.kept_aside.name} and started a new store; its cases run again"
            )
            print(f"balance-lab: warning: {self.notice}", file=sys.stderr)
            self.con = self._open()

    def _open(self) -> sqlite3.Connection:
        """Connect, check the file and create the tables; ``_Unusable`` when it is
        damaged or newer, ``ValueError`` when locked or unreadable."""
        try:
            con = sqlite3.connect(self.path, timeout=self.timeout_s)
        except sqlite3.Error as err:
            raise ValueError(f"the case store {self.path} cannot be opened: {err}") from None
        try:
            con.execute("PRAGMA journal_mode=WAL")
            # NORMAL: a committed transaction survives the process being killed (the WAL
            # is in the OS's hands); only an OS crash or power loss could drop the last.
            con.execute("PRAGMA synchronous=NORMAL")
            version = con.execute("PRAGMA user_version").fetchone()[0]
            if version > SCHEMA_VERSION:
                raise _Unusable(
                    "newer-schema",
                    f"was written by a newer balance-lab (schema {version}; this one "
                    f"reads {SCHEMA_VERSION})",
                )
            check = con.execute("PRAGMA quick_check").fetchone()[0]
            if check != "ok":
                raise _Unusable("damaged", f"is damaged ({check})")
            con.executescript(_SCHEMA)
            if version < SCHEMA_VERSION:
                con.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            con.commit()
            return con
        except _Unusable:
            con.close()
            raise
        except sqlite3.OperationalError as err:
            con.close()
            if "locked" in str(err) or "busy" in str(err):
                raise ValueError(
                    f"the case store {self.path} is locked by another process (waited "
                    f"{self.timeout_s:g} s): let that run finish, or give another --out"
                ) from None
            if "malformed" in str(err) or "not a database" in str(err):
                raise _Unusable("damaged", f"is damaged ({err})") from None
            raise ValueError(f"the case store {self.path} cannot be used: {err}") from None
        except sqlite3.DatabaseError as err:  # "file is not a database", "malformed"
            con.close()
            raise _Unusable("damaged", f"is damaged ({err})") from None

    def close(self) -> None:
        self.con.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # --- cases ---------------------------------------------------------------
    def get(self, key: str) -> dict | None:
        """The stored record of ``key`` (``status, result, error, wall_s, worker``), or
        None.  ``result`` is the decoded JSON."""
        row = self.con.execute(
            "SELECT status, result, error, wall_s, worker, trajectory IS NOT NULL "
            "FROM cases WHERE key = ?",
            (key,),
        ).fetchone()
        if row is None:
            return None
        status, result, error, wall_s, worker, has_traj = row
        return {
            "key": key,
            "status": status,
            "result": json.loads(result) if result is not None else None,
            "error": error,
            "wall_s": wall_s,
            "worker": worker,
            "has_trajectory": bool(has_traj),
        }

    def has(self, key: str) -> bool:
        """Whether ``key`` is stored (its record not read)."""
        return self.con.execute("SELECT 1 FROM cases WHERE key = ?", (key,)).fetchone() is not None

    @_writes
    def put(self, record: dict, description: dict) -> None:
        """Store one finished case and commit."""
        result = record.get("result")
        self.con.execute(
            "INSERT OR REPLACE INTO cases "
            "(key, description, status, result, error, trajectory, wall_s, worker, finished_at) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (
                record["key"],
                canonical_json(description),
                record["status"],
                canonical_json(result) if result is not None else None,
                record.get("error"),
                record.get("trajectory"),
                record.get("wall_s"),
                record.get("worker"),
                time.time(),
            ),
        )
        self.con.commit()

    def trajectory(self, key: str) -> pd.DataFrame | None:
        row = self.con.execute("SELECT trajectory FROM cases WHERE key = ?", (key,)).fetchone()
        if row is None or row[0] is None:
            return None
        return bytes_to_frame(row[0])

    @_writes
    def forget_errors(self, keys=None) -> int:
        """Delete errored cases (all, or those in ``keys``) so that they run again."""
        if keys is None:
            cur = self.con.execute("DELETE FROM cases WHERE status = 'error'")
        else:
            cur = self.con.executemany(
                "DELETE FROM cases WHERE status = 'error' AND key = ?", [(k,) for k in keys]
            )
        self.con.commit()
        return cur.rowcount

    def keys(self) -> set[str]:
        return {k for (k,) in self.con.execute("SELECT key FROM cases")}

    # --- bookkeeping ---------------------------------------------------------
    @_writes
    def link(self, study: str, key: str, role: str, controller: str, variant: str) -> None:
        self.con.execute(
            "INSERT OR IGNORE INTO study_cases VALUES (?, ?, ?, ?, ?)",
            (study, key, role, controller, variant),
        )

    @_writes
    def commit(self) -> None:
        self.con.commit()

    @_writes
    def begin_run(self, study: str, resolved: dict) -> int:
        cur = self.con.execute(
            "INSERT INTO runs (study, resolved, started_at, status) VALUES (?, ?, ?, 'running')",
            (study, canonical_json(resolved), time.time()),
        )
        self.con.commit()
        return int(cur.lastrowid)

    @_writes
    def end_run(self, run_id: int, wall_s: float, status: str = "done") -> None:
        self.con.execute(
            "UPDATE runs SET finished_at = ?, wall_s = ?, status = ? WHERE run_id = ?",
            (time.time(), wall_s, status, run_id),
        )
        self.con.commit()


def _keep_aside(path: Path, reason: str) -> Path:
    """Rename ``path`` (and its ``-wal`` and ``-shm`` files) to
    ``cases.<reason>-<UTC time>.sqlite``, a name not yet taken; return the new path."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    for n in range(1000):
        suffix = f"-{n}" if n else ""
        aside = path.with_name(f"{path.stem}.{reason}-{stamp}{suffix}{path.suffix}")
        if not aside.exists():
            break
    for extra in ("-wal", "-shm"):
        side = path.with_name(path.name + extra)
        if side.exists():
            side.replace(aside.with_name(aside.name + extra))
    path.replace(aside)
    return aside


def _connect_ro(path: Path) -> sqlite3.Connection:
    return sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=30.0)


def read_cases(folder: str | Path, study: str | None = None) -> pd.DataFrame:
    """The finished cases as a DataFrame, one row per case (and per study use of it
    when ``study`` is given): ``key, status, error, wall_s, worker``, the case
    description flattened (``controller.name``, ``disturbance.impulse_Ns``, ...) and
    the result's metrics.  Opens the database read-only, so it is safe to call while
    a run is writing."""
    path = Path(folder)
    if path.is_dir():
        path = path / STORE_NAME
    if not path.exists():
        raise ValueError(f"no case store at {str(path)!r}")
    try:
        con = _connect_ro(path)
    except sqlite3.Error as err:
        raise ValueError(f"the case store {path} cannot be opened: {err}") from None
    try:
        if study is None:
            rows = con.execute(
                "SELECT key, description, status, result, error, wall_s, worker FROM cases "
                "ORDER BY finished_at"
            ).fetchall()
            extra = [{} for _ in rows]
        else:
            joined = con.execute(
                "SELECT c.key, c.description, c.status, c.result, c.error, c.wall_s, c.worker, "
                "s.role, s.controller, s.variant FROM study_cases s JOIN cases c USING (key) "
                "WHERE s.study = ? ORDER BY c.finished_at",
                (study,),
            ).fetchall()
            rows = [r[:7] for r in joined]
            extra = [
                {"study": study, "role": r[7], "controller": r[8], "variant": r[9]} for r in joined
            ]
    except sqlite3.Error as err:
        raise ValueError(f"the case store {path} cannot be read: {err}") from None
    finally:
        con.close()
    records = []
    for (key, desc, status, result, error, wall_s, worker), ex in zip(rows, extra):
        rec = dict(ex)
        rec.update(key=key, status=status, error=error, wall_s=wall_s, worker=worker)
        flat = pd.json_normalize(json.loads(desc), sep=".").iloc[0].to_dict()
        rec.update({f"case.{k}": v for k, v in flat.items()})
        if result is not None:
            rec.update(json.loads(result))
        records.append(rec)
    return pd.DataFrame.from_records(records)
