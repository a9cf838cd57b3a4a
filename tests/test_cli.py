"""The ``balance-lab`` command: run, list, max-impulse, extensions, and a run killed
with SIGKILL that resumes without redoing its finished cases."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import controllers
from lab import cli
from lab.core.disturbances import Impulse
from lab.core.failure import FailureCriteria
from lab.core.models import double_pendulum, parse_model, parse_value
from lab.sim.simulate import simulate

ROOT = Path(__file__).resolve().parent.parent

GRID = """
[study]
name = "{name}"
title = "a small grid"
[disturbance]
impulse_Ns = {{ start = 0.0, stop = {stop}, step = 1.0 }}
[[controller]]
name = "lqr"
[[controller]]
name = "lqr_sat"
[output]
plots = ["sweep"]
"""


def write_study(tmp_path, name="grid", stop=4.0):
    p = tmp_path / f"{name}.toml"
    p.write_text(GRID.format(name=name, stop=stop))
    return p


def test_list_shows_studies_and_controllers(capsys):
    assert cli.main(["list"]) == 0
    out = capsys.readouterr().out
    for name in ("paper-fig6", "paper-fig5", "impulse-sweep", "readings", "lqr", "copr"):
        assert name in out


def test_run_writes_table_markdown_latex_manifest_and_plot(tmp_path, capsys):
    p = write_study(tmp_path)
    out = tmp_path / "res"
    code = cli.main(["run", str(p), "--out", str(out), "--jobs", "1", "--quiet", "--latex"])
    assert code == 0
    folder = out / "grid"
    for name in ("table.csv", "table.md", "table.tex", "manifest.json", "sweep.png"):
        assert (folder / name).exists(), name
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["resolved_study"]["name"] == "grid"
    assert manifest["packages"]["casadi"]
    assert "commit" in manifest["git"]
    assert manifest["session"]["wall_s"] > 0
    assert "10 cases computed" in capsys.readouterr().out


def test_run_with_a_missing_controller_fails_naming_it(tmp_path, capsys):
    p = tmp_path / "needs.toml"
    p.write_text("[disturbance]\nimpulse_Ns = [1.0]\n[[controller]]\nname = 'nonesuch'\n")
    assert cli.main(["run", str(p), "--out", str(tmp_path), "--jobs", "1", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "nonesuch" in err and "not registered" in err


def test_run_of_an_unknown_study_is_a_clear_error(capsys):
    assert cli.main(["run", "no-such-study", "--quiet"]) == 2
    assert "no-such-study" in capsys.readouterr().err


def test_max_impulse_prints_the_number_last(tmp_path, capsys):
    args = ["max-impulse", "lqr", "--resolution", "0.5", "--high", "20", "--probes", "5"]
    code = cli.main(args + ["--out", str(tmp_path), "--jobs", "1", "--quiet"])
    assert code == 0
    value = float(capsys.readouterr().out.strip().splitlines()[-1])
    # Oracle: the simulator itself, at the number and one resolution step above.
    model = double_pendulum()
    ctrl = controllers.make("lqr", model)
    assert simulate(model, ctrl, Impulse(value)).recovered
    assert not simulate(model, ctrl, Impulse(value + 0.5)).recovered


def test_max_impulse_with_friction_judges_slipping(tmp_path, capsys):
    # copr at mu = 0.3 slips long before its 23.6 N s without a cone
    args = ["max-impulse", "copr", "--friction", "0.3", "--resolution", "0.5", "--high", "20"]
    code = cli.main(args + ["--probes", "5", "--out", str(tmp_path), "--jobs", "1", "--quiet"])
    assert code == 0
    value = float(capsys.readouterr().out.strip().splitlines()[-1])
    # Oracle: the simulator with the same Coulomb rule, at the number and one step above.
    model = double_pendulum()
    ctrl = controllers.make("copr", model)
    rule = FailureCriteria(friction=0.3)
    assert simulate(model, ctrl, Impulse(value), criteria=rule).recovered
    above = simulate(model, ctrl, Impulse(value + 0.5), criteria=rule)
    assert above.failure == "slip"
    assert simulate(model, ctrl, Impulse(value + 0.5)).recovered  # the cone decided it


def test_value_and_model_parsing():
    assert parse_value("0.5") == 0.5 and parse_value("[1, 2]") == [1, 2]
    assert parse_value("printed") == "printed"
    assert parse_model("table2") == (
        "double_pendulum",
        {"m1": 25.0, "m2": 45.0, "L1": 0.9, "L2": 0.5},
    )
    assert parse_model("double_pendulum:m1=30") == ("double_pendulum", {"m1": 30})


def test_extension_modules_add_their_subcommands(tmp_path, monkeypatch):
    (tmp_path / "ext_demo.py").write_text(
        textwrap.dedent(
            """
            def add_cli(subparsers):
                p = subparsers.add_parser("demo")
                p.set_defaults(func=lambda args: 7)
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    parser = cli.build_parser(modules=("ext_demo", "not_written_yet"))
    args = parser.parse_args(["demo"])
    assert args.func(args) == 7
    # bench is kept as it was.
    assert parser.parse_args(["bench", "--repeats", "2"]).repeats == 2


def _count(db: Path) -> int:
    if not db.exists():
        return 0
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5)
        try:
            return con.execute("SELECT COUNT(*) FROM cases").fetchone()[0]
        finally:
            con.close()
    except sqlite3.OperationalError:  # the table is not created yet
        return 0


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "lab", *args]


def test_sigkill_mid_run_then_resume(tmp_path):
    p = write_study(tmp_path, name="killme", stop=30.0)  # 2 x 31 cases
    total = 62
    out = tmp_path / "res"
    db = out / "cases.sqlite"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        _cli("run", str(p), "--out", str(out), "--jobs", "1", "--quiet"),
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,  # its own process group: SIGKILL reaches all of it
    )
    deadline = time.monotonic() + 60
    while _count(db) < 5 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()
    done_before = _count(db)
    assert 5 <= done_before < total, "the kill must land in the middle of the run"
    con = sqlite3.connect(db)
    stamps = dict(con.execute("SELECT key, finished_at FROM cases"))
    con.close()

    def run_to_end(folder):
        return subprocess.run(
            _cli("run", str(p), "--out", str(folder), "--jobs", "1", "--quiet"),
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )

    resumed = run_to_end(out)
    assert resumed.returncode == 0, resumed.stderr
    assert f"{total - done_before} cases computed, {done_before} from the store" in resumed.stdout
    con = sqlite3.connect(db)
    after = dict(con.execute("SELECT key, finished_at FROM cases"))
    con.close()
    assert len(after) == total
    assert all(after[k] == v for k, v in stamps.items())  # not one finished case redone

    fresh = tmp_path / "fresh"
    straight = run_to_end(fresh)
    assert straight.returncode == 0, straight.stderr
    assert without_case_key(out / "killme" / "table.csv") == without_case_key(
        fresh / "killme" / "table.csv"
    )


def without_case_key(csv: Path) -> list[str]:
    """The CSV's lines, bit for bit, minus the case_key column: the key hashes the
    lab's source too, and other work in a shared tree may edit it between two runs."""
    lines = csv.read_text().splitlines()
    col = lines[0].split(",").index("case_key")
    assert col == len(lines[0].split(",")) - 1  # the last column, so a split is safe
    return [line.rsplit(",", 1)[0] for line in lines]


@pytest.mark.parametrize("argv", [["run", "--help"], ["max-impulse", "--help"]])
def test_help_mentions_the_shared_options(argv, capsys):
    with pytest.raises(SystemExit):
        cli.main(argv)
    out = capsys.readouterr().out
    for opt in ("--out", "--jobs", "--scheduler", "--quiet"):
        assert opt in out


def test_compare_results_finds_a_changed_cell_and_ignores_timing(tmp_path):
    from lab.cli.results import compare_folders

    head = "study,controller,max_impulse_Ns,solve_us_p50,case_key\n"
    for side, (value, timing, key) in {
        "a": ("8.5", "12.0", "k1"),
        "b": ("8.5", "99.0", "k2"),
    }.items():
        (tmp_path / side / "s").mkdir(parents=True)
        (tmp_path / side / "s" / "table.csv").write_text(head + f"s,lqr,{value},{timing},{key}\n")
    assert compare_folders(tmp_path / "a", tmp_path / "b") == {"s": "same"}
    # one digit of a result differs: found, and the exit code says so
    (tmp_path / "b" / "s" / "table.csv").write_text(head + "s,lqr,8.50000001,12.0,k1\n")
    assert compare_folders(tmp_path / "a", tmp_path / "b") == {
        "s": "values differ in max_impulse_Ns"
    }
    assert cli.main(["compare-results", str(tmp_path / "a"), str(tmp_path / "b")]) == 1


def test_bench_study_times_cold_runs_of_a_study(tmp_path, capsys):
    """``balance-lab bench --study PATH --repeats 2``: two runs, each a fresh process
    into a new folder (so the second is cold too: it computes every case again), and a
    median; a study that fails to run is a one-line error naming it."""
    from lab.cli import bench

    p = write_study(tmp_path, stop=1.0)
    assert cli.main(["bench", "--study", str(p), "--repeats", "2", "--jobs", "1"]) == 0
    out = capsys.readouterr().out
    assert "cold results folder" in out and "n=2" in out
    times = [float(t) for t in out.split("(all: ")[1].split(" s)")[0].split(", ")]
    assert len(times) == 2 and all(t > 0 for t in times)
    with pytest.raises(ValueError, match=r"study = 'no-such-study'.*failed"):
        bench.bench_study("no-such-study", 1)
    assert cli.main(["bench", "--study", str(p), "--repeats", "0"]) == 2
    assert "--repeats = 0 is not allowed" in capsys.readouterr().err


def test_max_impulse_offers_the_registered_engines_and_refuses_others(capsys):
    from lab.sim.engines import ENGINES

    parser = cli.build_parser()
    assert parser.parse_args(["max-impulse", "lqr"]).engine == "lab"
    for name in ENGINES:
        assert parser.parse_args(["max-impulse", "lqr", "--engine", name]).engine == name
    with pytest.raises(SystemExit) as exit_:
        cli.main(["max-impulse", "lqr", "--engine", "bullet"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "--engine" in err and "'bullet'" in err and "'mujoco'" in err


def test_the_terminal_table_leaves_a_missing_number_empty(capsys):
    import math

    import pandas as pd

    from lab.cli.studies import _print_table

    _print_table(
        pd.DataFrame(
            {"controller": ["lqr", "copr"], "paper_max_impulse_Ns": [math.nan, 23.0]}
        )
    )
    out = capsys.readouterr().out
    assert "nan" not in out.lower()
    lqr = next(line for line in out.splitlines() if line.startswith("lqr"))
    assert lqr.split() == ["lqr"]  # its paper cell is empty
    assert "23" in out


def test_bench_wholebody_prints_a_row_per_alternative_and_push():
    """The whole-body benchmark's table: one row per alternative and push, each with its
    percentiles in order (median <= p90 <= p99 <= max) and a wall time."""
    pytest.importorskip("mujoco")
    from lab.cli import bench

    lines = bench.bench_wholebody(repeats=1, t_final=0.1, pushes=(0.0,))
    rows = lines[2:]
    assert [r.split("  ")[0].strip() for r in rows] == [lbl for lbl, _ in bench.WHOLEBODY_ROWS]
    for row in rows:
        p50, p90, p99, top = (float(v) for v in row.split("N")[1].split()[:4])
        assert 0 < p50 <= p90 <= p99 <= top
