"""Peak memory of the driver over a long sweep: 1,000 against 10,000 trials.

The driver (:mod:`lab.engine.runner`) is what must stay bounded: it stores each
result as it arrives and keeps nothing per case (no trajectory, record or
description; the table is read back from the store in chunks), so the two peaks
differ by the table the run returns.  To measure the driver alone, each case
is answered by a canned record (one real trial of the study, run once, with its
compressed trajectory) instead of a simulation; everything else is the real path:
planning, the store (one commit per case, trajectories written as blobs), the table.

    python -m lab.cli.bench_memory            # 1,000 and 10,000, side by side
    python -m lab.cli.bench_memory 2000 5000  # other sizes

Each size runs in a fresh process (peak RSS only grows).
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

STUDY = """
[study]
name = "memory"
[disturbance]
impulse_Ns = {{ start = 0.0, stop = {stop}, step = 0.001 }}
[[controller]]
name = "lqr"
[output]
trajectories = true
"""


class Canned(cf.Executor):
    """Answers every case at ``submit`` with ``record`` (its key replaced, and a copy
    of its trajectory blob, as a worker's answer would have: a driver that kept them
    would show it, 10,000 x the blob)."""

    def __init__(self, record: dict):
        self.record = record

    def submit(self, fn, desc, /):
        from lab.engine.store import case_key

        fut: cf.Future = cf.Future()
        blob = self.record["trajectory"]
        fut.set_result({**self.record, "key": case_key(desc), "trajectory": bytes(bytearray(blob))})
        return fut


def measure(n: int) -> dict:
    from lab.engine import study as S
    from lab.engine.cases import run_case
    from lab.engine.runner import execute

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "memory.toml"
        path.write_text(STUDY.format(stop=round((n - 1) * 0.001, 3)))
        st = S.load(path)
        assert len(st.disturbance.impulse_Ns) == n
        from lab.engine.plan import base_desc, grid_disturbances

        desc = {**base_desc(st, st.controllers[0], "x"), "disturbance": grid_disturbances(st)[5]}
        record = run_case(desc)  # one real trial: its result and trajectory blob
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        tracemalloc.start()
        t0 = time.perf_counter()
        tables, stats = execute([st], out=Path(tmp) / "out", executor=Canned(record), window=4)
        wall = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        store_mb = (Path(tmp) / "out" / "cases.sqlite").stat().st_size / 2**20
        return {
            "trials": n,
            "rows": len(tables["memory"].table),
            "stored": stats.computed,
            "wall_s": round(wall, 1),
            "peak_traced_MB": round(peak / 2**20, 1),
            "peak_rss_MB": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "rss_before_MB": round(rss0, 1),
            "blob_kB": round(len(record["trajectory"] or b"") / 1024, 1),
            "store_MB": round(store_mb, 1),
        }


def main(argv: list[str]) -> int:
    if argv[:1] == ["--one"]:
        print(json.dumps(measure(int(argv[1]))))
        return 0
    sizes = [int(a) for a in argv] or [1000, 10000]
    rows = []
    for n in sizes:
        out = subprocess.run(
            [sys.executable, "-m", "lab.cli.bench_memory", "--one", str(n)],
            capture_output=True,
            text=True,
            check=True,
        )
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    keys = list(rows[0])
    print(" ".join(f"{k:>15}" for k in keys))
    for r in rows:
        print(" ".join(f"{r[k]!s:>15}" for k in keys))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
