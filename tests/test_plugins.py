"""Plug-in controllers from outside the lab: a ``.py`` file beside a study (the
docs' example, ``docs/examples/my_controllers.py``), a module name, the CLI's
``--plugin``; imported in the driver and in every worker (serial, a spawned process
pool, a Dask local cluster); a plug-in that fails to import is an error naming it.
The entry-point group is tested from an installed wheel in tests/test_wheel.py.

The oracle: the example plug-in ``lqr_cheap`` is the lab's ``lqr`` with R scaled, so
its rows must equal, bit for bit, those of the in-tree ``lqr`` given the same R.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import shutil
import sys
from pathlib import Path

import pytest

import controllers
import lab
from lab import cli
from lab.engine import executors
from lab.engine import study as S

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "examples"
# Columns that name the controller rather than describe what it did.
NAMING = ["controller", "variant", "paper_max_impulse_Ns", "paper_note", "case_key"]


@pytest.fixture(autouse=True)
def restore_registry():
    """Each test's plug-ins are forgotten after it (registry, imported files), so that
    the registry-wide tests elsewhere see the lab's own controllers only."""
    from controllers import registry
    from lab.core import plugins

    before = (dict(registry._REGISTRY), dict(registry._DEFAULT_MODEL))
    files = dict(plugins._LOADED_FILES)
    yield
    for path, module in list(plugins._LOADED_FILES.items()):
        if path not in files:
            del plugins._LOADED_FILES[path]
            sys.modules.pop(module, None)
    sys.modules.pop("named_plugin_mod", None)
    for reg, old in zip((registry._REGISTRY, registry._DEFAULT_MODEL), before):
        reg.clear()
        reg.update(old)


@pytest.fixture
def study_dir(tmp_path):
    """The docs' plug-in study and its plug-in file, copied to a fresh folder."""
    for f in ("my_controllers.py", "plugin-study.toml"):
        shutil.copy(EXAMPLES / f, tmp_path / f)
    return tmp_path


def _same_behaviour(table):
    """The plug-in's rows equal the in-tree lqr's rows (exactly: the same law)."""
    assert (table["error"] == "").all(), table["error"].tolist()
    plug = table[table.controller == "lqr_cheap"].drop(columns=NAMING).reset_index(drop=True)
    tree = table[table.controller == "lqr"].drop(columns=NAMING).reset_index(drop=True)
    assert len(plug) == 2
    # No tolerance: the same compiled law on the same plant gives the same floats.
    timing = list(executors_timing())  # the measured columns present in this table
    assert plug.drop(columns=timing, errors="ignore").equals(
        tree.drop(columns=timing, errors="ignore")
    )


def executors_timing():
    from lab.engine.table import TIMING_COLUMNS

    return TIMING_COLUMNS


def test_study_plugins_are_resolved_beside_the_study_file(study_dir):
    st = S.load(study_dir / "plugin-study.toml")
    assert st.plugins == (str((study_dir / "my_controllers.py").resolve()),)
    S.check_runnable(st)  # imports the plug-in
    assert "lqr_cheap" in controllers.available()


def test_plugin_file_runs_serially_and_in_a_spawned_pool(study_dir):
    st = S.load(study_dir / "plugin-study.toml")
    serial = lab.run_study(
        st, out=study_dir / "a", executor=executors.SerialExecutor(), write=False
    )
    _same_behaviour(serial)
    # spawn: the worker inherits nothing, so it must import the plug-in from the case.
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
        spawned = lab.run_study(st, out=study_dir / "b", executor=pool, write=False)
    _same_behaviour(spawned)


def test_plugin_file_runs_on_a_dask_local_cluster(study_dir):
    distributed = pytest.importorskip("dask.distributed")
    st = S.load(study_dir / "plugin-study.toml")
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        table = lab.run_study(
            st, out=study_dir / "c", scheduler=cluster.scheduler_address, write=False
        )
    _same_behaviour(table)


def test_plugin_by_module_name(study_dir, monkeypatch):
    (study_dir / "named_plugin_mod.py").write_text(
        "import controllers\n\n\n"
        "@controllers.register('lqr_named')\n"
        "def lqr_named(model):\n"
        "    return controllers.make('lqr', model)\n"
    )
    monkeypatch.syspath_prepend(str(study_dir))
    st = S.from_dict(
        {
            "study": {"name": "named", "plugins": ["named_plugin_mod"]},
            "disturbance": {"impulse_Ns": [1.0]},
            "controller": [{"name": "lqr_named"}],
        }
    )
    assert st.plugins == ("named_plugin_mod",)  # a module name stays a name
    S.check_runnable(st)
    assert "lqr_named" in controllers.available()


def test_cli_plugin_flag_on_run_and_max_impulse(study_dir, capsys, monkeypatch):
    monkeypatch.chdir(study_dir)
    (study_dir / "flag_plugin.py").write_text(
        "import controllers\n\n\n"
        "@controllers.register('lqr_flag')\n"
        "def lqr_flag(model):\n"
        "    return controllers.make('lqr', model)\n"
    )
    (study_dir / "flag.toml").write_text(
        '[disturbance]\nimpulse_Ns = [1.0]\n\n[[controller]]\nname = "lqr_flag"\n'
    )
    args = ["--plugin", "flag_plugin.py", "--out", "out", "--jobs", "1", "--quiet"]
    assert cli.main(["run", "flag.toml", *args]) == 0
    assert (study_dir / "out" / "flag" / "table.csv").exists()
    mi = ["max-impulse", "lqr_flag", "--resolution", "2", "--probes", "3", *args]
    assert cli.main(mi) == 0
    value = float(capsys.readouterr().out.strip().splitlines()[-1])
    # Oracle: the same law through the in-tree name gives the same number.
    assert cli.main(["max-impulse", "lqr", *mi[2:]]) == 0
    assert float(capsys.readouterr().out.strip().splitlines()[-1]) == value


def test_a_plugin_that_fails_to_import_names_module_and_reason(tmp_path, capsys):
    bad = tmp_path / "broken_ctrl.py"
    bad.write_text("raise RuntimeError('the gains file is missing')\n")
    with pytest.raises(ValueError, match="broken_ctrl.py.*RuntimeError: the gains file"):
        controllers.load_plugins([str(bad)])
    with pytest.raises(ValueError, match="'no_such_plugin_xyz'.*ModuleNotFoundError"):
        controllers.load_plugins(["no_such_plugin_xyz"])
    with pytest.raises(ValueError, match="plugins.*no such file"):
        S.from_dict(
            {
                "study": {"plugins": ["missing.py"]},
                "disturbance": {"impulse_Ns": [1.0]},
                "controller": [{"name": "lqr"}],
            },
            file=str(tmp_path / "x.toml"),
        )
    with pytest.raises(ValueError, match=r"\[study\] plugins = 3 is not allowed"):
        S.from_dict({"study": {"plugins": 3}, "controller": [{"name": "lqr"}]})
    # The CLI says it in one line, no traceback.
    code = cli.main(["run", "paper-fig6", "--plugin", str(bad), "--quiet", "--jobs", "1"])
    err = capsys.readouterr().err
    assert code == 2 and "broken_ctrl.py" in err and "Traceback" not in err


def test_a_plugin_file_is_imported_once_per_process(study_dir):
    path = str(study_dir / "my_controllers.py")
    controllers.load_plugins([path])
    n = len(sys.modules)
    controllers.load_plugins([path, path])  # no second import, no "already registered"
    assert len(sys.modules) == n


def test_list_studies_dir_and_new_study_template(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["new-study", "my-first"]) == 0
    assert cli.main(["new-study", "my-first"]) == 2  # never overwritten
    st = S.load(tmp_path / "my-first.toml")  # the template loads as written...
    assert st.name == "my-first" and st.kind == "grid"
    S.check_runnable(st)  # ...and runs
    shutil.copy(EXAMPLES / "plugin-study.toml", tmp_path / "plugin-study.toml")
    shutil.copy(EXAMPLES / "my_controllers.py", tmp_path / "my_controllers.py")
    capsys.readouterr()
    assert cli.main(["list", "--studies", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "my-first.toml" in out and "paper-fig6" in out
    line = next(x for x in out.splitlines() if "plugin-study.toml" in x)
    assert "not registered" not in line and "invalid" not in line
    assert cli.main(["list", "--studies", str(tmp_path / "nope")]) == 2
    assert "--studies" in capsys.readouterr().err
    assert cli.main(["new-study", "../bad name"]) == 2
