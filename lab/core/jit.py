"""CasADi Functions compiled to C, cached per process tree, and evaluated in place.

:func:`compile_function` shares common subexpressions and, where a C compiler is found
(:func:`jit_enabled`), compiles the Function to a shared library kept in this process
tree's JIT folder under a hash of its C source, the compiler and the flag; a process
(or a forked worker) that finds the library there loads it instead of compiling again.
:class:`Buffered` evaluates a Function on numpy arrays bound once, converting and
allocating nothing per call.

The JIT folder (:data:`JIT_DIR`, ``balance-lab-jit-<pid>-*`` in the temporary folder,
CasADi's own work directory too) is made by the process that first imports this
module; the workers it forks share it.  It is removed when that process exits, and
:func:`sweep_stale_jit_dirs` removes the folders of processes that died before they
could (their pid, in the name, is no longer alive).  The compile times and the choice
of flags: ``docs/performance.md``.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import functools
import gc
import hashlib
import multiprocessing
import multiprocessing.util
import os
import re
import shlex
import shutil
import subprocess
import tempfile

import casadi as ca
import numpy as np

JIT_PREFIX = "balance-lab-jit-"
_OWNER = re.compile(re.escape(JIT_PREFIX) + r"(\d+)-")


def _alive(pid: int) -> bool:
    """Is there a process with this id (``kill(pid, 0)``: no signal, only the check)?"""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, owned by someone else
        return True
    return True


def sweep_stale_jit_dirs(root: str | None = None) -> list[str]:
    """Remove the JIT folders in ``root`` (default: the temporary folder) whose owning
    process, the pid in the folder's name, is gone; returns the paths removed.  A
    folder whose name carries no pid (or the pid of a live process) is left alone."""
    root = tempfile.gettempdir() if root is None else str(root)
    removed = []
    with contextlib.suppress(OSError):
        for name in os.listdir(root):
            m = _OWNER.match(name)
            path = os.path.join(root, name)
            if m is None or not os.path.isdir(path) or _alive(int(m.group(1))):
                continue
            shutil.rmtree(path, ignore_errors=True)
            if not os.path.exists(path):
                removed.append(path)
    return removed


sweep_stale_jit_dirs()
JIT_DIR = tempfile.mkdtemp(prefix=f"{JIT_PREFIX}{os.getpid()}-")
_JIT_PID = os.getpid()
ca.GlobalOptions.setTempWorkDir(JIT_DIR + os.sep)
_HELD: list = []  # caches of compiled Functions: dropped before the folder goes


def forget_at_exit(cache) -> None:
    """Clear ``cache`` (a dict of compiled Functions) before the JIT folder is removed
    at exit: CasADi deletes a compiled Function's files when the Function goes."""
    _HELD.append(cache)


def _remove_jit_dir() -> None:
    if os.getpid() != _JIT_PID:  # a forked worker: the folder is its parent's
        return
    for cache in _HELD:
        cache.clear()
    gc.collect()
    shutil.rmtree(JIT_DIR, ignore_errors=True)


atexit.register(_remove_jit_dir)
if multiprocessing.parent_process() is not None:  # pool workers skip atexit
    multiprocessing.util.Finalize(None, _remove_jit_dir, exitpriority=0)


@functools.cache
def jit_enabled() -> bool:
    """Compile to C with CasADi's JIT?  ``BALANCE_LAB_JIT=0`` turns it off; by default
    it is on wherever a C compiler (``$CC`` or ``gcc``) is found.  JIT and CasADi's
    virtual machine give the same numbers."""
    flag = os.environ.get("BALANCE_LAB_JIT", "auto").lower()
    if flag in ("0", "false", "no", "off"):
        return False
    return shutil.which(os.environ.get("CC", "gcc")) is not None


def compile_function(
    name, inputs, outputs, in_names, out_names, optimize: str = "-O1", differentiable=False
) -> ca.Function:
    """``casadi.Function(name, inputs, outputs, in_names, out_names)`` with common
    subexpressions shared and, where :func:`jit_enabled`, compiled with the C
    compiler's ``optimize`` flag (gcc without ``-ffast-math`` gives the same numbers
    bit for bit at every level), from the JIT folder's cache where it is there.

    A library loaded so has no derivatives: a ``differentiable`` Function (an NLP's
    rows, which CasADi differentiates) is compiled by CasADi's own JIT, uncached.  A
    Function that calls a compiled library cannot be compiled itself (``RuntimeError``
    when its library does not load): build it of the uncompiled pieces."""
    opts = {"cse": True}
    if jit_enabled() and differentiable:
        opts.update(jit=True, compiler="shell", jit_options={"flags": [optimize], "verbose": False})
    f = ca.Function(name, inputs, outputs, in_names, out_names, opts)
    return _compile_c(f, optimize) if jit_enabled() and not differentiable else f


def _compile_c(f: ca.Function, optimize: str) -> ca.Function:
    """``f`` compiled (the code CasADi's own JIT generates, so the same numbers)."""
    gen = ca.CodeGenerator(f.name(), {"with_header": False})
    gen.add(f)
    source = gen.dump()
    cc = os.environ.get("CC", "gcc")
    digest = hashlib.sha256("\0".join([source, cc, optimize]).encode()).hexdigest()[:24]
    lib = os.path.join(JIT_DIR, f"{f.name()}-{digest}.so")
    if not os.path.exists(lib):
        fd, c_file = tempfile.mkstemp(suffix=".c", dir=JIT_DIR)
        tmp = c_file[:-2] + ".so"
        try:
            with os.fdopen(fd, "w") as out:
                out.write(source)
            cmd = [*shlex.split(cc), "-fPIC", "-shared", optimize, c_file, "-o", tmp]
            done = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if done.returncode != 0:
                raise RuntimeError(f"compiling {f.name()} failed ({' '.join(cmd)}): {done.stderr}")
            os.replace(tmp, lib)  # atomic: another process sees the whole library or none
        finally:
            for leftover in (c_file, tmp):
                with contextlib.suppress(OSError):
                    os.remove(leftover)
    try:  # every symbol resolved now: a missing one is an error here, not a crash later
        ctypes.CDLL(lib, mode=os.RTLD_NOW | os.RTLD_LOCAL)
    except OSError as err:
        raise RuntimeError(
            f"the compiled {f.name()} does not load ({err}): a Function that calls a "
            "compiled library cannot be compiled itself; build it from the uncompiled "
            "pieces and compile it whole"
        ) from None
    return ca.external(f.name(), lib)


class Buffered:
    """A CasADi Function evaluated in place (``casadi.FunctionBuffer``): each input and
    output is a numpy array of its nonzeros (column-major), bound once, so a call
    converts and allocates nothing.  ``args`` and ``res`` may pass arrays to bind
    instead of new ones (another Buffered's outputs: the QP reads the QP data where
    they are written; MuJoCo's own arrays).  Every input and output is bound:
    CasADi's HPIPM interface crashes on an unbound one.  ``rebind``: bind the
    pointers anew before every call (a conic clears its result pointers while it
    evaluates: bound once, HPIPM's step was written on the first call only).  A
    failing evaluation raises ``RuntimeError`` as a call does."""

    def __init__(self, fn: ca.Function, args: dict | None = None, rebind: bool = False,
                 res: dict | None = None):
        self.fn = fn
        self._buf, self._eval = fn.buffer()
        args, res = args or {}, res or {}
        self.args = [args[i] if i in args else np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.res = [res[i] if i in res else np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        sides = (("input", self.args, fn.nnz_in), ("output", self.res, fn.nnz_out))
        for kind, arrays, nnz in sides:
            for i, a in enumerate(arrays):
                if a.dtype != np.float64 or not a.flags.c_contiguous or a.size != nnz(i):
                    raise ValueError(f"{kind} {i} of {fn.name()}: {nnz(i)} contiguous doubles")
        self._views = [memoryview(a) for a in self.args], [memoryview(r) for r in self.res]
        self._rebind = bool(rebind)
        self._bind()

    def _bind(self) -> None:
        set_arg, set_res = self._buf.set_arg, self._buf.set_res
        for i, v in enumerate(self._views[0]):
            set_arg(i, v)
        for i, v in enumerate(self._views[1]):
            set_res(i, v)

    def __call__(self) -> None:
        if self._rebind:
            self._bind()
        self._eval()

    def stats(self) -> dict:
        return self._buf.stats()
