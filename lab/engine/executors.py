"""Executors: where cases run (this process, a process pool, a Dask cluster).

A process-pool worker ends within about a second of its driver's death, however the
driver died (``kill -9`` included): on Linux the kernel sends it SIGKILL when the
driver goes (``prctl(PR_SET_PDEATHSIG)``), and on every platform a thread in the worker
watches its parent and ends the worker when the parent is gone (:func:`_worker_init`).
A Dask cluster is not started by the lab (``--scheduler`` connects to one), so its
workers are the cluster's to manage.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import os
import signal
import sys
import threading
import time

# How often a worker's watch thread looks for its parent [s]: the longest a worker
# outlives its driver where the kernel's death signal is not available.
PARENT_POLL_S = 0.5

# --- executors ---------------------------------------------------------------------


class SerialExecutor(cf.Executor):
    """Runs each call at ``submit`` in this process (``--jobs 1``)."""

    def submit(self, fn, /, *args, **kwargs):
        fut: cf.Future = cf.Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as err:  # noqa: BLE001
            fut.set_exception(err)
        return fut


def default_jobs() -> int:
    return os.cpu_count() or 1


@contextlib.contextmanager
def make_executor(jobs: int | None = None, scheduler: str | None = None):
    """Yield ``(executor, description, window)``: a Dask cluster's executor if
    ``scheduler`` is given, else in-process for ``jobs == 1``, else a process pool of
    ``jobs`` workers (default: the number of cores).  ``window`` is how many cases the
    driver keeps submitted at once (see :class:`lab.engine.session.Driver`)."""
    if scheduler:
        try:
            from dask.distributed import Client
        except ImportError:
            raise ValueError(
                "--scheduler needs dask.distributed, which is not installed: "
                "pip install 'balance-lab[distributed]'"
            ) from None
        client = Client(scheduler)
        try:
            threads = client.nthreads()  # {worker address: threads}
            label = f"dask.distributed at {scheduler} ({len(threads)} workers)"
            yield client.get_executor(pure=False), label, max(4, 2 * sum(threads.values()))
        finally:
            client.close()
        return
    jobs = default_jobs() if jobs is None else int(jobs)
    if jobs < 1:
        raise ValueError(f"jobs = {jobs!r} is not allowed: it must be >= 1")
    if jobs == 1:
        yield SerialExecutor(), "in-process (jobs = 1)", 1
        return
    method, ctx = _mp_context()
    pool = cf.ProcessPoolExecutor(
        max_workers=jobs, mp_context=ctx, initializer=_worker_init, initargs=(os.getpid(),)
    )
    with pool as ex:
        # Start every worker now, before the driver starts any thread (progress bar).
        for f in [ex.submit(_ready) for _ in range(jobs)]:
            f.result()
        yield ex, f"process pool ({jobs} workers, {method})", jobs + 1


def _ready() -> int:
    return os.getpid()


# One worker per core: the numerical libraries' own threads would only compete with
# the other workers.  threadpoolctl limits the thread pools already loaded (numpy's
# OpenBLAS, inherited from the driver); CasADi loads its own OpenBLAS and OpenMP
# (IPOPT's MUMPS) later, when a worker builds its first NLP, and reads these.  A
# value the user set wins.  paper-fig6 from a cold folder: docs/performance.md.
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}


def _worker_init(parent_pid: int) -> None:
    """In each pool worker: one thread per numerical library (:data:`WORKER_ENV`), and
    end when the driver ``parent_pid`` dies.  The kernel's parent-death signal (Linux)
    is immediate; the watch thread is the fallback (and covers the parent having died
    before the signal was armed)."""
    from threadpoolctl import threadpool_limits

    for var, value in WORKER_ENV.items():
        os.environ.setdefault(var, value)
    if all(os.environ[var] == value for var, value in WORKER_ENV.items()):
        threadpool_limits(1)
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            import ctypes

            PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    threading.Thread(
        target=_watch_parent, args=(parent_pid,), name="watch-driver", daemon=True
    ).start()


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(PARENT_POLL_S)
    os._exit(1)  # the driver is gone: nobody will read this worker's results


def _mp_context():
    """Worker processes by ``fork`` where the platform has it (Linux): the workers
    inherit the imported lab, and a script calling :func:`run_study` needs no
    ``if __name__ == "__main__"`` guard.  Elsewhere ``spawn`` (macOS, Windows), where
    a script needs that guard, as with any process pool.  No worker touches the
    parent's SQLite connection (only the driver writes the store)."""
    import multiprocessing

    if "fork" in multiprocessing.get_all_start_methods() and sys.platform != "darwin":
        return "fork", multiprocessing.get_context("fork")
    return "spawn", multiprocessing.get_context("spawn")
