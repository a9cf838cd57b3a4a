"""The real wheel: built from a copy of the source tree, installed (not editable) into a
fresh virtual environment together with a small plug-in package, and run from a
temporary folder that holds no source.

The fresh environment has no ``lab`` of its own but the installed wheel: the heavy
dependencies (CasADi, NumPy, Dask, ...) come from the running interpreter's
site-packages through a ``.pth`` file, which adds those folders to ``sys.path`` without
running their ``.pth`` files, so the editable install of the source tree stays out.
The test asserts where ``lab`` and the data come from.
"""

from __future__ import annotations

import csv
import os
import shutil
import site
import subprocess
import sys
import sysconfig
import textwrap
from pathlib import Path

import pytest

import lab.engine.study as S

ROOT = Path(__file__).resolve().parents[1]
SKIP = (".git", ".venv", "results", "build", "site", "*.egg-info", "__pycache__", ".*cache")
SKIP += ("dask-worker-space", "jit_tmp*", "tmp_casadi_compiler_shell*")

PLUGIN_PYPROJECT = """\
[build-system]
requires = ["setuptools>=68"]
build-backend = "setuptools.build_meta"

[project]
name = "balance-lab-demo-plugin"
version = "0.1"

[project.entry-points."balance_lab.controllers"]
demo = "demo_ctrl"                      # the module registers lqr_ep itself
lqr_ep_factory = "demo_ctrl:factory"    # a factory, registered under the entry's name

[tool.setuptools]
py-modules = ["demo_ctrl"]
"""
PLUGIN_MODULE = """\
import controllers


@controllers.register("lqr_ep")
def lqr_ep(model):
    return controllers.make("lqr", model)


def factory(model):
    return controllers.make("lqr", model)
"""
TINY = """\
[study]
name = "tiny"

[disturbance]
impulse_Ns = [3.0]

[[controller]]
name = "lqr"

[[controller]]
name = "lqr_ep"

[[controller]]
name = "lqr_ep_factory"
"""
# Inside the environment: the entry-point controllers on a Dask local cluster (its
# workers are fresh processes: they find the plug-ins by the entry points).
DASK_SCRIPT = """\
from pathlib import Path

import dask.distributed as dd

import lab


def main():
    with dd.LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None) as c:
        t = lab.run_study("tiny.toml", scheduler=c.scheduler_address, out="results-dask")
    assert (t["error"] == "").all(), t["error"].tolist()
    same = {(s, c) for s, c in zip(t.survived, t.max_cop_m)}
    print("dask", sorted(t.controller), same)
    assert len(t) == 3 and len(same) == 1, t
    assert Path("results-dask/tiny/table.csv").exists()


if __name__ == "__main__":  # the cluster's worker processes import this file
    main()
"""


def _build(src: Path, dist: Path) -> Path:
    # pip's build isolation fetches the build backend named in [build-system].
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", str(src), "-w", str(dist)],
        check=True,
        capture_output=True,
        text=True,
    )
    name = src.name.replace("-", "_")
    return next(dist.glob(f"{name}-*.whl"))


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "balance-lab"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(*SKIP))
    plugin = tmp / "balance-lab-demo-plugin"
    plugin.mkdir()
    (plugin / "pyproject.toml").write_text(PLUGIN_PYPROJECT)
    (plugin / "demo_ctrl.py").write_text(PLUGIN_MODULE)
    dist = tmp / "dist"
    try:
        wheels = [_build(src, dist), _build(plugin, dist)]
    except subprocess.CalledProcessError as err:
        pytest.fail(f"building the wheels failed:\n{err.stdout}\n{err.stderr}")
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    py = venv / "bin" / "python"
    purelib = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    deps |= set(site.getsitepackages())
    (Path(purelib) / "_balance_lab_deps.pth").write_text("\n".join(sorted(deps)) + "\n")
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps"]
        + [str(w) for w in wheels],
        check=True,
    )
    work = tmp / "work"
    work.mkdir()
    (work / "tiny.toml").write_text(TINY)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    return SimpleEnv(venv, work, env, Path(purelib))


class SimpleEnv:
    def __init__(self, venv, work, env, purelib):
        self.venv, self.work, self.env, self.purelib = venv, work, env, purelib

    def run(self, *args, timeout=120):
        exe = self.venv / "bin" / args[0]
        proc = subprocess.run(
            [str(exe), *args[1:]],
            cwd=self.work,
            env=self.env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        assert proc.returncode == 0, f"{args}: exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
        return proc.stdout


def test_the_wheel_lists_every_package_of_the_source_tree():
    import tomllib

    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(conf["packages"])
    on_disk = {
        ".".join(p.parent.relative_to(ROOT).parts)
        for top in ("lab", "controllers", "studies")
        for p in (ROOT / top).rglob("__init__.py")
    }
    assert on_disk <= listed, f"add to pyproject's packages: {sorted(on_disk - listed)}"
    assert conf["package-dir"]["lab.data"] == "data"


def test_installed_lab_reads_its_package_data_not_the_source(installed):
    out = installed.run(
        "python",
        "-c",
        textwrap.dedent(
            """
            import lab, lab.core.paper as P, lab.engine.study as S
            from lab.analysis.human import EXAMPLE_CSV, load_recording
            print(lab.__file__)
            print(P.DATA_DIR)
            print(S.STUDY_DIR)
            print(len(S.available()), S.load("paper-fig6").title)
            print(load_recording(EXAMPLE_CSV).t.size)
            """
        ),
    )
    lab_file, data_dir, study_dir, studies, samples = out.strip().splitlines()
    for p in (lab_file, data_dir, study_dir):
        assert Path(p).is_relative_to(installed.purelib), p  # not the source tree
    assert data_dir.endswith(os.path.join("lab", "data"))
    assert int(studies.split()[0]) == len(S.available())  # every shipped study, installed
    assert int(samples) == 301  # data/human_example.csv: 3 s at 100 Hz, t = -0.5 .. 2.5


def test_installed_cli_lists_and_runs_a_study_into_results_of_the_cwd(installed):
    out = installed.run("balance-lab", "list")
    assert "paper-fig6" in out and "lqr_ep" in out and "lqr_ep_factory" in out
    out = installed.run("balance-lab", "run", "tiny.toml", "--jobs", "2", "--quiet")
    assert "process pool" in out
    with open(installed.work / "results" / "tiny" / "table.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["controller"] for r in rows] == ["lqr", "lqr_ep", "lqr_ep_factory"]
    assert all(r["error"] == "" for r in rows), rows
    # The entry-point controllers are lqr itself: the very same numbers on the same push.
    assert len({(r["survived"], r["max_cop_m"], r["max_tau0_Nm"]) for r in rows}) == 1, rows


def test_installed_entry_point_plugins_run_on_a_dask_cluster(installed):
    pytest.importorskip("dask.distributed")
    (installed.work / "dask_run.py").write_text(DASK_SCRIPT)
    assert "dask" in installed.run("python", "dask_run.py")
