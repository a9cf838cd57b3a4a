"""What a real robot adds to the paper's ideal case: imperfect sensing, imperfect
actuation, and a plant that is not the model the controller was designed on.

They enter only through the simulator (:func:`lab.simulate` takes ``sensing`` and
``actuation``) and through the plant's parameters (:func:`perturbed`); a controller
cannot tell a robustness study from an ideal one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from lab.core.params import ChainParams, as_real, check_positive, check_range

VELOCITY_SOURCES = ("true", "finite_difference")


def _nonneg(name: str, value: float) -> float:
    v = as_real(name, value)
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"{name} = {value!r} is not allowed: it must be a finite number >= 0")
    return v


@dataclass(frozen=True)
class Sensing:
    """The controller sees ``y(t_k) = x(t_k - delay_s) + noise`` at each control sample.

    * ``noise_q_rad`` / ``noise_v_radps``: standard deviations of independent Gaussian
      noise on every joint angle and rate, drawn from ``numpy.random.default_rng(seed)``
      (the same seed gives the same noise on any machine and executor).
    * ``delay_s``: measurement delay, a whole number of control periods.
    * ``velocity``: ``"true"`` (measured rates, plus noise) or ``"finite_difference"``
      (rates from consecutive measured angles, ``(q_k - q_{k-1}) / T``).
    """

    noise_q_rad: float = 0.0
    noise_v_radps: float = 0.0
    delay_s: float = 0.0
    velocity: str = "true"
    seed: int = 0

    def __post_init__(self) -> None:
        _nonneg("noise_q_rad", self.noise_q_rad)
        _nonneg("noise_v_radps", self.noise_v_radps)
        _nonneg("delay_s", self.delay_s)
        if self.velocity not in VELOCITY_SOURCES:
            raise ValueError(
                f"velocity = {self.velocity!r} is not allowed: choose one of {VELOCITY_SOURCES}"
            )
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed = {self.seed!r} is not allowed: it must be an integer >= 0")

    @property
    def ideal(self) -> bool:
        return (
            self.noise_q_rad == 0
            and self.noise_v_radps == 0
            and self.delay_s == 0
            and self.velocity == "true"
        )


@dataclass(frozen=True)
class Actuation:
    """Between the controller's command and the joint.

    * ``torque_limit_Nm``: |tau_i| clamped to this (one number for all joints, or one
      per joint; ``None``: unlimited).
    * ``lag_s``: a first-order actuator, ``dtau_a/dt = (sat(tau_cmd) - tau_a) / lag_s``.
    * ``torque_rate_limit_Nmps``: that rate clamped to +-this; it acts on the lag's
      dynamics, so it needs ``lag_s > 0``.
    * ``control_period_s``: continuous controllers are sampled at this period instead
      of ideally (their internal state still integrates with the plant; only the
      measurement is held).  Default, when any imperfection is present: 1 ms.
      Sampled controllers keep their own ``period_s``.
    """

    torque_limit_Nm: float | tuple[float, ...] | None = None
    torque_rate_limit_Nmps: float | tuple[float, ...] | None = None
    lag_s: float = 0.0
    control_period_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("torque_limit_Nm", "torque_rate_limit_Nmps"):
            val = getattr(self, name)
            if val is None:
                continue
            arr = np.atleast_1d(np.asarray(val, dtype=float))
            if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                raise ValueError(f"{name} = {val!r} is not allowed: every entry must be > 0")
        _nonneg("lag_s", self.lag_s)
        if self.torque_rate_limit_Nmps is not None and self.lag_s == 0:
            raise ValueError(
                f"torque_rate_limit_Nmps = {self.torque_rate_limit_Nmps!r} needs lag_s > 0 "
                "(the rate limit acts on the actuator's first-order dynamics)"
            )
        if self.control_period_s is not None:
            check_positive("control_period_s", self.control_period_s)

    @property
    def ideal(self) -> bool:
        return (
            self.torque_limit_Nm is None
            and self.torque_rate_limit_Nmps is None
            and self.lag_s == 0
            and self.control_period_s is None
        )

    def limits(self, nu: int) -> tuple[np.ndarray, np.ndarray]:
        """(torque limit, rate limit) per joint, ``inf`` where unlimited."""

        def per_joint(name, val):
            if val is None:
                return np.full(nu, np.inf)
            arr = np.atleast_1d(np.asarray(val, dtype=float))
            if arr.size == 1:
                return np.full(nu, float(arr[0]))
            if arr.size != nu:
                raise ValueError(f"{name} = {val!r} is not allowed: give 1 or {nu} values")
            return arr

        return (
            per_joint("torque_limit_Nm", self.torque_limit_Nm),
            per_joint("torque_rate_limit_Nmps", self.torque_rate_limit_Nmps),
        )


class Measurement:
    """The sensing model over one trial: a delay line, seeded noise, and optionally
    finite-difference rates.  ``observe(k, x)`` takes the true state at control sample
    ``k`` and returns what the controller sees."""

    def __init__(self, sensing: Sensing, nq: int, period_s: float, x_before: np.ndarray):
        self.s = sensing
        self.nq = nq
        self.T = period_s
        n_delay = sensing.delay_s / period_s
        self.n_delay = int(round(n_delay))
        if abs(self.n_delay - n_delay) > 1e-9:
            raise ValueError(
                f"delay_s = {sensing.delay_s!r} is not allowed with a control period of "
                f"{period_s!r} s: it must be a whole number of periods"
            )
        self.rng = np.random.default_rng(sensing.seed)
        # before the trial the robot stood still at x_before: the delay line starts full
        x_before = np.array(x_before, dtype=float)
        self.history: list[np.ndarray] = [x_before] * self.n_delay
        self.prev_q: np.ndarray = x_before[:nq].copy()

    def observe(self, x: np.ndarray) -> np.ndarray:
        self.history.append(np.array(x, dtype=float))
        delayed = self.history[-1 - self.n_delay]
        noise = np.concatenate(
            [
                self.rng.normal(0.0, 1.0, self.nq) * self.s.noise_q_rad,
                self.rng.normal(0.0, 1.0, self.nq) * self.s.noise_v_radps,
            ]
        )
        y = delayed + noise
        if self.s.velocity == "finite_difference":
            q = y[: self.nq].copy()
            y[self.nq :] = (q - self.prev_q) / self.T
            self.prev_q = q
        return y


def perturbed(
    params: ChainParams,
    mass: float | tuple[float, ...] = 0.0,
    length: float | tuple[float, ...] = 0.0,
    com: float | tuple[float, ...] = 0.0,
    seed: int | None = None,
) -> ChainParams:
    """A plant whose link masses, lengths and centre-of-mass fractions differ from
    ``params`` by stated fractions.

    With ``seed=None`` the fractions are applied as given (one number for all links or
    one per link; ``mass=0.1`` makes every link 10 % heavier).  With a seed, each
    link's fraction is drawn uniformly from ``[-f, +f]``.  Inertias scale as
    ``m L^2`` so a uniform rod stays a uniform rod.  The plant's parameters are on the
    returned object: a test reads them back.
    """
    n = params.n
    rng = None if seed is None else np.random.default_rng(seed)

    def fractions(name, f):
        arr = np.atleast_1d(np.asarray(f, dtype=float))
        if arr.size == 1:
            arr = np.full(n, float(arr[0]))
        if arr.size != n or not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} = {f!r} is not allowed: give 1 or {n} finite fractions")
        if np.any(np.abs(arr) >= 1):
            raise ValueError(f"{name} = {f!r} is not allowed: fractions must lie in (-1, 1)")
        return arr if rng is None else rng.uniform(-np.abs(arr), np.abs(arr))

    fm, fl, fc = fractions("mass", mass), fractions("length", length), fractions("com", com)
    links = []
    for i, link in enumerate(params.links):
        m = link.mass_kg * (1 + fm[i])
        L = link.length_m * (1 + fl[i])
        c = check_range(f"{link.name or 'link'}.com_frac", link.com_frac * (1 + fc[i]), 0.0, 1.0)
        inertia = None
        if link.inertia_kgm2 is not None:
            inertia = link.inertia_kgm2 * (1 + fm[i]) * (1 + fl[i]) ** 2
        links.append(replace(link, mass_kg=m, length_m=L, com_frac=c, inertia_kgm2=inertia))
    return replace(params, links=tuple(links), name=f"{params.name}~perturbed")


LATENCY_MODELS = ("ideal", "one_period")


def check_latency(latency) -> str | float:
    """The timing model of a trial: ``"ideal"``, ``"one_period"``, or a fixed latency in
    seconds (a finite number >= 0; ``0`` is ``"ideal"``).  Returns it normalised."""
    if isinstance(latency, str):
        if latency not in LATENCY_MODELS:
            raise ValueError(
                f"latency = {latency!r} is not allowed: choose one of {LATENCY_MODELS} "
                "or give a number of seconds >= 0"
            )
        return latency
    if isinstance(latency, bool) or not isinstance(latency, (int, float, np.integer, np.floating)):
        raise ValueError(
            f"latency = {latency!r} is not allowed: choose one of {LATENCY_MODELS} "
            "or give a number of seconds >= 0"
        )
    value = _nonneg("latency", latency)
    return "ideal" if value == 0 else value


def latency_seconds(latency, period_s: float) -> float:
    """[s] the time from a control sample to the instant its command starts acting:
    0 for ``"ideal"``, one control period for ``"one_period"``, else the number given."""
    latency = check_latency(latency)
    if latency == "ideal":
        return 0.0
    if latency == "one_period":
        return float(period_s)
    return float(latency)


def latency_budget_s(latency, period_s: float) -> float:
    """[s] the longest solve that keeps real time under ``latency``: the command must be
    ready when it is due to act, and the next sample needs the processor one period
    later, so ``min(latency, period)``; for ``"ideal"`` (a command needing no time,
    which no computer keeps) the loose condition of keeping pace, one period."""
    lat = latency_seconds(latency, period_s)
    return float(period_s) if lat == 0 else min(lat, float(period_s))
