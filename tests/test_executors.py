"""Executors (lab.engine.executors): where cases run.  Oracles: process ids (a pool's
worker is another process whose parent is this one) and the environment the workers
are documented to set."""

from __future__ import annotations

import os

import pytest

from lab.engine import executors


def boom():
    raise RuntimeError("inside")


def env_and_parent():
    return os.getpid(), os.getppid(), {k: os.environ.get(k) for k in executors.WORKER_ENV}


def test_the_serial_executor_runs_at_submit_and_keeps_the_exception():
    seen = []
    fut = executors.SerialExecutor().submit(seen.append, 1)
    assert seen == [1] and fut.done() and fut.result() is None
    bad = executors.SerialExecutor().submit(boom)
    with pytest.raises(RuntimeError, match="inside"):
        bad.result()


def test_one_job_is_this_process_with_a_window_of_one():
    with executors.make_executor(1) as (ex, label, window):
        assert isinstance(ex, executors.SerialExecutor)
        assert window == 1 and "in-process" in label
        assert ex.submit(os.getpid).result() == os.getpid()


@pytest.mark.parametrize("jobs", [0, -3])
def test_fewer_than_one_job_is_refused_naming_the_value(jobs):
    with pytest.raises(ValueError, match=rf"jobs = {jobs} is not allowed: it must be >= 1"):
        with executors.make_executor(jobs):
            pass


def test_a_pool_runs_cases_in_child_processes_with_one_thread_each(monkeypatch):
    for var in executors.WORKER_ENV:  # a value the user set would win: none set here
        monkeypatch.delenv(var, raising=False)
    with executors.make_executor(2) as (ex, label, window):
        assert window == 3 and "process pool (2 workers" in label
        got = [ex.submit(env_and_parent).result() for _ in range(4)]
    for pid, parent, env in got:
        assert pid != os.getpid() and parent == os.getpid()
        assert env == executors.WORKER_ENV
