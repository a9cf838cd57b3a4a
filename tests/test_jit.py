"""Tests of ``lab.core.jit``: the JIT folder and its sweep, compiled Functions, Buffered.

Oracles: the operating system's own process table (a child that has exited and been
reaped is gone; this process is alive), CasADi's uncompiled virtual machine for the
compiled numbers, and CasADi's ordinary call for the in-place one.
"""

from __future__ import annotations

import os
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from lab.core import jit


def _dead_pid() -> int:
    """The id of a process that has exited and been reaped (so no longer exists)."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def _folders(root, dead: int) -> dict[str, str]:
    names = {
        "dead": f"{jit.JIT_PREFIX}{dead}-abc123",
        "live": f"{jit.JIT_PREFIX}{os.getpid()}-def456",
        "no_pid": f"{jit.JIT_PREFIX}xyz789",
        "other": "someone-elses-folder",
    }
    paths = {k: os.path.join(root, v) for k, v in names.items()}
    for p in paths.values():
        os.mkdir(p)
        with open(os.path.join(p, "f.so"), "w") as out:
            out.write("x")
    return paths


def test_sweep_removes_only_the_folders_of_gone_processes(tmp_path):
    paths = _folders(tmp_path, _dead_pid())
    removed = jit.sweep_stale_jit_dirs(tmp_path)
    assert removed == [paths["dead"]]
    assert not os.path.exists(paths["dead"])
    for kept in ("live", "no_pid", "other"):
        assert os.path.isdir(paths[kept]), kept


def test_a_new_process_sweeps_at_import_and_names_its_folder_by_its_pid(tmp_path):
    """Importing the module in a fresh process (its temporary folder ``tmp_path``)
    removes the dead process's folder, keeps the live one's, and makes its own folder
    named for its own pid, which it removes at exit."""
    paths = _folders(tmp_path, _dead_pid())
    code = (
        "import os; from lab.core import jit\n"
        "print(os.getpid()); print(jit.JIT_DIR)\n"
    )
    env = dict(os.environ, TMPDIR=str(tmp_path), BALANCE_LAB_JIT="0")
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    pid, jit_dir = done.stdout.split()
    assert not os.path.exists(paths["dead"])
    assert os.path.isdir(paths["live"]) and os.path.isdir(paths["no_pid"])
    assert os.path.basename(jit_dir).startswith(f"{jit.JIT_PREFIX}{pid}-")
    assert os.path.dirname(jit_dir) == str(tmp_path)
    assert not os.path.exists(jit_dir)  # removed by its owner at exit


def test_this_process_folder_carries_its_pid():
    assert os.path.basename(jit.JIT_DIR).startswith(f"{jit.JIT_PREFIX}{os.getpid()}-")
    assert os.path.isdir(jit.JIT_DIR)


def test_compiled_function_gives_the_virtual_machines_numbers():
    """gcc without -ffast-math evaluates the generated C in the VM's order: the same
    doubles, bit for bit."""
    x = ca.SX.sym("x", 3)
    expr = ca.vertcat(ca.sin(x[0]) * x[1] + ca.exp(x[2]), x[0] ** 3 / (1 + x[1] ** 2))
    plain = ca.Function("jit_probe_vm", [x], [expr], ["x"], ["y"])
    compiled = jit.compile_function("jit_probe", [x], [expr], ["x"], ["y"])
    rng = np.random.default_rng(0)
    for _ in range(20):
        v = rng.normal(size=3)
        np.testing.assert_array_equal(np.asarray(compiled(v)), np.asarray(plain(v)))


def test_buffered_evaluates_in_place_as_a_call_does():
    x, y = ca.SX.sym("x", 2), ca.SX.sym("y", 2, 2)
    fn = ca.Function("buf_probe", [x, y], [ca.mtimes(y, x), ca.sum1(x)], ["x", "y"], ["z", "s"])
    b = jit.Buffered(fn)
    rng = np.random.default_rng(1)
    for _ in range(5):
        xv, yv = rng.normal(size=2), rng.normal(size=(2, 2))
        b.args[0][:] = xv
        b.args[1][:] = yv.ravel(order="F")  # the nonzeros, column-major
        b()
        z, s = fn(xv, yv)
        np.testing.assert_array_equal(b.res[0], np.asarray(z).ravel())
        np.testing.assert_array_equal(b.res[1], np.asarray(s).ravel())


def test_buffered_refuses_an_array_of_the_wrong_size():
    x = ca.SX.sym("x", 3)
    fn = ca.Function("buf_size_probe", [x], [2 * x])
    with pytest.raises(ValueError, match="input 0 of buf_size_probe: 3 contiguous doubles"):
        jit.Buffered(fn, {0: np.zeros(2)})


def test_compile_function_caches_one_library_and_refuses_a_compiled_piece():
    """The same function compiled twice in a process is one library in the JIT folder
    (the second loads it); a Function calling a compiled piece cannot be compiled
    itself, and says so instead of crashing the process at its first call."""
    if not jit.jit_enabled():
        pytest.skip("no C compiler: nothing is compiled")
    x = ca.SX.sym("x", 2)
    before = set(os.listdir(jit.JIT_DIR))
    f1 = jit.compile_function("jit_cache_probe", [x], [ca.sin(x) * x[0]], ["x"], ["y"])
    f2 = jit.compile_function("jit_cache_probe", [x], [ca.sin(x) * x[0]], ["x"], ["y"])
    new = [n for n in set(os.listdir(jit.JIT_DIR)) - before if n.startswith("jit_cache_probe")]
    assert len(new) == 1 and new[0].endswith(".so"), new
    np.testing.assert_array_equal(np.array(f1([0.3, 0.7])), np.array(f2([0.3, 0.7])))
    np.testing.assert_array_equal(np.array(f1([0.3, 0.7])).ravel(), np.sin([0.3, 0.7]) * 0.3)
    X = ca.MX.sym("X", 2)
    with pytest.raises(RuntimeError, match="cannot be compiled itself"):
        jit.compile_function("jit_composite_probe", [X], [2 * f1(X)], ["x"], ["y"])
