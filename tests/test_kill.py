"""Kills at random points: a run killed with SIGKILL (while computing, while the store
commits, while the table, the plots or the manifest are written) resumes to the table
of an uninterrupted run, without computing a finished case twice; a killed driver
leaves no worker running; two runs on one folder at once stay correct; output files
are replaced atomically."""

from __future__ import annotations

import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import psutil
import pytest

from lab.engine import study as S
from lab.engine.table import table_equal
from lab.reports import atomic

ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT)}

TINY = """
[study]
name = "tiny"
title = "the kill test"
[simulation]
t_final_s = 1.0
note = "the kill test: short trials, so that a run is a few seconds"
[disturbance]
impulse_Ns = [2.0, 6.0, 10.0, 14.0, 18.0, 22.0]
[[controller]]
name = "lqr"
[[controller]]
name = "lqr_sat"
[output]
plots = ["sweep"]
"""
N_CASES = 12  # 6 impulses x 2 controllers


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The study file, and the table of an uninterrupted run (in this process, one job:
    the oracle shares no process, executor or store with the runs under test)."""
    from lab.run import run_studies

    folder = tmp_path_factory.mktemp("kill")
    path = folder / "tiny.toml"
    path.write_text(TINY)
    run_studies([S.load(path)], out=folder / "straight", jobs=1)
    return path, pd.read_csv(folder / "straight" / "tiny" / "table.csv")


def _start(study: Path, out: Path, jobs: int = 2) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "lab", "run", str(study), "--out", str(out)]
        + ["--jobs", str(jobs), "--quiet"],
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own group, so that cleanup reaches every process
    )


def _finished(db: Path) -> dict[str, float]:
    """{case key: finished_at} of the store, read-only (as a notebook would)."""
    if not db.exists():
        return {}
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10)
    try:
        return dict(con.execute("SELECT key, finished_at FROM cases"))
    except sqlite3.OperationalError:  # the tables are not created yet
        return {}
    finally:
        con.close()


def _check_outputs_whole(folder: Path) -> None:
    """What a reader sees at any moment: no file, or a whole one."""
    if (folder / "table.csv").exists():
        assert len(pd.read_csv(folder / "table.csv")) == N_CASES
    if (folder / "manifest.json").exists():
        assert json.loads((folder / "manifest.json").read_text())["rows"] == N_CASES
    if (folder / "sweep.png").exists():
        assert (folder / "sweep.png").read_bytes()[-8:] == b"IEND\xaeB`\x82"  # PNG's end


def _kill_driver(proc: subprocess.Popen) -> None:
    """SIGKILL the driver only (as ``kill -9 PID`` does), then clean up its group."""
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    time.sleep(0.2)
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # a worker left behind would be a bug (below)
    except ProcessLookupError:
        pass


def test_killed_at_random_moments_a_run_resumes_to_the_uninterrupted_table(tiny, tmp_path):
    study, straight = tiny
    out = tmp_path / "res"
    db = out / "cases.sqlite"
    seed = random.randrange(10**6)
    rng = random.Random(seed)
    seen: dict[str, float] = {}
    kills = []
    # A kill at a random moment (start-up included), one at a random moment after the
    # run's first commit (computing, committing), one as soon as an output file is
    # being written (its temporary file appears), then a run to the end.
    for moment in ("random", "computing", "writing"):
        proc = _start(study, out)
        t0 = time.monotonic()
        at = rng.uniform(0.5, 8.0)  # [s] the CLI takes ~5 s to start on two shared cores
        base = len(seen)
        while proc.poll() is None and time.monotonic() - t0 < 60:
            if moment == "random" and time.monotonic() - t0 > at:
                break
            if moment == "computing" and len(_finished(db)) > base:
                time.sleep(rng.uniform(0.0, 1.0))  # [s] a case takes ~0.5 s
                break
            if moment == "writing" and any((out / "tiny").glob(".*.tmp*")):
                break
            _check_outputs_whole(out / "tiny")
            time.sleep(0.002)
        if proc.poll() is None:
            _kill_driver(proc)
            kills.append((moment, round(time.monotonic() - t0, 2), len(_finished(db))))
        _check_outputs_whole(out / "tiny")
        now = _finished(db)
        assert all(now[k] == v for k, v in seen.items()), f"a case redone (seed {seed})"
        seen = now
    done = subprocess.run(
        [sys.executable, "-m", "lab", "run", str(study), "--out", str(out), "--quiet"]
        + ["--jobs", "2"],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    final = _finished(db)
    assert len(final) == N_CASES
    assert all(final[k] == v for k, v in seen.items()), f"a case redone (seed {seed})"
    assert f"{N_CASES - len(seen)} cases computed, {len(seen)} from the store" in done.stdout
    table = pd.read_csv(out / "tiny" / "table.csv")
    assert table_equal(table, straight), f"seed {seed}, kills {kills}"
    con = sqlite3.connect(db)
    runs = con.execute("SELECT status FROM runs ORDER BY run_id").fetchall()
    con.close()
    # one row per start that got as far as the store, the last one done; one killed
    # while writing its outputs had finished its cases, so it is "done" too
    assert runs[-1] == ("done",) and {r for (r,) in runs} <= {"running", "done"}
    assert len(runs) <= 4 and kills, (runs, kills)
    assert not list((out / "tiny").glob(".*.tmp*"))  # stale temporary files removed
    print(f"seed {seed}: kills (moment, after s, cases stored) {kills}")


def test_two_runs_on_one_folder_at_once_give_the_right_table(tiny, tmp_path):
    study, straight = tiny
    out = tmp_path / "shared"
    a, b = _start(study, out, jobs=1), _start(study, out, jobs=1)
    for proc in (a, b):
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err
    assert len(_finished(out / "cases.sqlite")) == N_CASES  # a case both ran is one row
    assert table_equal(pd.read_csv(out / "tiny" / "table.csv"), straight)


def _workers(pid: int) -> list[psutil.Process]:
    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def _gone(p: psutil.Process) -> bool:
    try:
        return p.status() == psutil.STATUS_ZOMBIE  # ended, not yet reaped
    except psutil.NoSuchProcess:
        return True


def test_a_killed_driver_leaves_no_worker_running(tmp_path):
    study = tmp_path / "long.toml"
    study.write_text(  # long enough that the kill lands while both workers compute
        TINY.replace('"tiny"', '"long"').replace(
            "[2.0, 6.0, 10.0, 14.0, 18.0, 22.0]", "{ start = 0.0, stop = 30.0, step = 0.5 }"
        )
    )
    proc = _start(study, tmp_path / "res")
    try:
        t0 = time.monotonic()
        while len(_workers(proc.pid)) < 2 and time.monotonic() - t0 < 60:
            time.sleep(0.05)
        workers = _workers(proc.pid)
        assert len(workers) >= 2, proc.stderr.read() if proc.poll() is not None else ""
        time.sleep(0.5)  # let them take cases
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        t_kill = time.monotonic()
        while not all(_gone(w) for w in workers) and time.monotonic() - t_kill < 10:
            time.sleep(0.05)
        alive = [w.pid for w in workers if not _gone(w)]
        # 3 s: the parent-death signal is immediate; the watch thread polls every 0.5 s
        assert not alive and time.monotonic() - t_kill < 3.0, f"workers {alive} outlived"
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


# --- atomic output files --------------------------------------------------------------


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "table.csv"
    target.write_text("old\n")
    with pytest.raises(RuntimeError):
        with atomic.replacing(target) as tmp:
            tmp.write_text("half a ta")
            raise RuntimeError("killed here")
    assert target.read_text() == "old\n"
    assert list(tmp_path.iterdir()) == [target]
    atomic.write_text(target, "new\n")
    assert target.read_text() == "new\n" and list(tmp_path.iterdir()) == [target]


def test_temporary_files_of_a_dead_writer_are_removed_and_a_live_ones_kept(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], text=True,
                          capture_output=True).stdout.strip()  # fmt: skip
    stale = tmp_path / f".table.csv.{dead}-abcd.tmp.csv"
    live = tmp_path / f".sweep.png.{os.getpid()}-abcd.tmp.png"
    other = tmp_path / ".hidden"
    for p in (stale, live, other):
        p.write_text("x")
    assert atomic.remove_stale(tmp_path) == [stale]
    assert sorted(tmp_path.iterdir()) == sorted([live, other])
