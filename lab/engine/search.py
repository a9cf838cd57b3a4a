"""The search for the largest survivable impulse (``[search]``).

Probes on an evenly spaced grid in ``[low_Ns, high_Ns]`` first, then bisection between
the last surviving probe and the first failing one, on the grid of multiples of
``resolution_Ns``.  This **assumes survival is monotone in the impulse between the
bracket's ends**; the coarse probes check it cheaply, and a row whose probes are not
monotone (a survival above a failure) says so (``monotone = False``,
``non_monotone_Ns``).  The result is then the edge below the *first* failure, the
conservative reading.  A probe that errors counts as a failure and is reported in
``probe_errors``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from lab.engine import study as S

# --- bisection ---------------------------------------------------------------------


@dataclass
class Search:
    """Largest survivable impulse on the grid ``low + k * resolution`` (k integer):
    coarse probes, then bisection (see the module docstring for the assumption)."""

    spec: S.SearchSpec
    results: dict[int, bool] = field(default_factory=dict)
    errors: dict[int, str] = field(default_factory=dict)
    lo: int | None = None
    hi: int | None = None
    done: bool = False
    outcome: str = ""

    def __post_init__(self) -> None:
        s = self.spec
        self.k0 = round(s.low_Ns / s.resolution_Ns)
        self.n = round((s.high_Ns - s.low_Ns) / s.resolution_Ns)
        self.probes = sorted({round(i * self.n / (s.probes - 1)) for i in range(s.probes)})

    def value(self, k: int) -> float:
        """[N s] the impulse at grid index ``k``."""
        return round((self.k0 + k) * self.spec.resolution_Ns, 10)

    def wanted(self) -> list[int]:
        """Grid indices whose outcome the search needs now and does not know."""
        if self.done:
            return []
        if self.lo is None and self.hi is None:
            missing = [k for k in self.probes if k not in self.results]
            if missing:
                return missing
            self._bracket()
            if self.done:
                return []
        mid = (self.lo + self.hi) // 2
        while mid in self.results and not self.done:  # known already: apply it
            self.lo, self.hi = (mid, self.hi) if self.results[mid] else (self.lo, mid)
            self._check_done()
            mid = (self.lo + self.hi) // 2
        return [] if self.done else [mid]

    def _bracket(self) -> None:
        fails = [k for k in self.probes if not self.results[k]]
        if not fails:
            self.lo, self.hi, self.done = self.probes[-1], None, True
            self.outcome = "survived the whole bracket (max_impulse_Ns is a lower bound)"
            return
        f = fails[0]
        if f == self.probes[0]:
            self.lo, self.hi, self.done = None, f, True
            self.outcome = "failed at the bracket's low end"
            return
        self.lo, self.hi = self.probes[self.probes.index(f) - 1], f
        self._check_done()

    def _check_done(self) -> None:
        if self.hi - self.lo <= 1:
            self.done = True
            self.outcome = "bracketed"

    def feed(self, k: int, survived: bool, error: str | None = None) -> None:
        self.results[k] = bool(survived)
        if error:
            self.errors[k] = error
        if self.lo is not None and self.hi is not None and not self.done:
            if self.lo < k < self.hi:
                if survived:
                    self.lo = k
                else:
                    self.hi = k
                self._check_done()

    @property
    def non_monotone(self) -> list[int]:
        """Probe indices that survived above a failing probe."""
        first_fail = next((k for k in self.probes if not self.results.get(k, True)), None)
        if first_fail is None:
            return []
        return [k for k in self.probes if k > first_fail and self.results.get(k)]

    def estimate(self) -> int:
        """Cases this search will need in all (for the progress bar)."""
        step = self.n / max(1, len(self.probes) - 1)
        return len(self.probes) + max(0, math.ceil(math.log2(max(step, 1.0))))

    def summary(self) -> dict:
        s = self.spec
        nm = self.non_monotone
        return {
            "max_impulse_Ns": self.value(self.lo) if self.lo is not None else math.nan,
            "first_failure_Ns": self.value(self.hi) if self.hi is not None else math.nan,
            "resolution_Ns": s.resolution_Ns,
            "low_Ns": s.low_Ns,
            "high_Ns": s.high_Ns,
            "outcome": self.outcome,
            "monotone": not nm,
            "non_monotone_Ns": " ".join(f"{self.value(k):g}" for k in nm),
            "cases_run": len(self.results),
            "probe_errors": len(self.errors),
        }


def bisect(spec: S.SearchSpec, survives: Callable[[float], bool]) -> Search:
    """Run a :class:`Search` against a plain function (serially); for tests and for
    searches over something other than the simulator."""
    s = Search(spec)
    while not s.done:
        wanted = s.wanted()
        if not wanted and not s.done:
            raise RuntimeError(f"search stalled: {s.summary()}")
        for k in wanted:
            s.feed(k, survives(s.value(k)))
    return s
