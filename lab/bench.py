"""Benchmarks (``balance-lab bench``): medians and spread over repeated runs, the
alternatives side by side in one run, since these machines are noisy.

Not timed tests: nothing here asserts a time.  It prints.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from lab import rollout
from lab.disturbances import Impulse
from lab.models import double_pendulum
from lab.simulate import simulate


def timed(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def summary(name: str, seconds: list[float], unit: float = 1e-3, label: str = "ms") -> str:
    s = np.asarray(seconds) / unit
    q1, q3 = np.percentile(s, [25, 75])
    return (
        f"{name:<44} median {statistics.median(s):9.2f} {label}   IQR [{q1:8.2f}, {q3:8.2f}]"
        f"   min {s.min():8.2f}   n={len(s)}"
    )


def python_loop(model, controller, impulse_Ns: float, t_final: float, dt: float) -> np.ndarray:
    """The alternative to the compiled rollout: the same compiled closed-loop step,
    called once per step from Python."""
    n_steps = int(round(t_final / dt))
    step = rollout.step_function(controller, dt, 1)
    W = np.zeros((model.nq, 1))
    W[-1, 0] = 1.0
    at = np.array([0.5])
    x = np.concatenate([np.zeros(model.nx), controller.initial_state(np.zeros(model.nx))])
    zero = np.zeros(1)
    x = np.array(step(x, zero, np.array([impulse_Ns]), W, at)[0]).ravel()
    for _ in range(n_steps - 1):
        x = np.array(step(x, zero, zero, W, at)[0]).ravel()
    return x


def bench_simulator(repeats: int = 7, t_final: float = 5.0, dt: float = 1e-4) -> list[str]:
    import controllers

    model = double_pendulum()
    lines = [f"closed-loop simulation, double pendulum, {t_final} s at dt = {dt} s, RK4"]
    # copr_hip beside copr: the cost of its allocation; its Python loop would only
    # repeat copr's comparison
    for name, with_loop in (("lqr", True), ("copr", True), ("copr_hip", False)):
        ctrl = controllers.make(name, model)
        simulate(model, ctrl, Impulse(10.0), t_final=t_final, dt=dt)  # compile once
        lines.append(
            summary(
                f"{name}: compiled rollout (lab.simulate)",
                timed(
                    lambda c=ctrl: simulate(model, c, Impulse(10.0), t_final=t_final, dt=dt),
                    repeats,
                ),
            )
        )
        if not with_loop:
            continue
        lines.append(
            summary(
                f"{name}: same step, Python loop",
                timed(
                    lambda c=ctrl: python_loop(model, c, 10.0, t_final, dt), max(2, repeats // 3)
                ),
            )
        )
    return lines


def bench_controllers(repeats: int = 3) -> list[str]:
    """Per-step cost of every sampled controller over a closed-loop run."""
    import controllers

    lines = ["per-sample controller cost over a closed-loop 17 Ns trial (solve_us from info)"]
    for name in controllers.available():
        model = controllers.default_model(name)
        ctrl = controllers.make(name, model)
        if ctrl.kind != "sampled":
            lines.append(f"{name:<44} continuous: compiled into the rollout, no per-step cost")
            continue
        samples: list[float] = []
        walls: list[float] = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            traj = simulate(model, ctrl, Impulse(17.0))
            walls.append(time.perf_counter() - t0)
            if "solve_us" in traj.info:
                # info is held over each control period: one value per sample
                per = max(1, int(round(ctrl.period_s / traj.meta["record_dt"])))
                samples.extend(traj.info["solve_us"][:-1:per] * 1e-6)
        if samples:
            lines.append(summary(f"{name}: solve time per sample", samples, 1e-6, "us"))
        else:  # no per-sample solve time reported (nmpc plans): the whole trial
            lines.append(summary(f"{name}: wall time per 5 s trial", walls, 1.0, "s"))
    return lines


def bench_clqr_backends(repeats: int = 3, impulse_Ns: float = 17.0) -> list[str]:
    """Per-sample QP solve time of ``clqr``'s three back-ends side by side, each over
    ``repeats`` closed-loop trials of an ``impulse_Ns`` push (Fig. 9), 1.0 s lookahead."""
    import controllers

    model = double_pendulum()
    lines = [
        f"clqr per-sample solve time (info solve_us), 1.0 s lookahead, closed-loop "
        f"{impulse_Ns:g} Ns trial x {repeats}"
    ]
    for backend in ("osqp", "cvxpy-osqp", "cvxpy-clarabel"):
        ctrl = controllers.make("clqr", model, backend=backend)
        us, fallbacks = [], 0
        for _ in range(repeats):
            # recorded once per control period; the last record repeats the last sample
            traj = simulate(model, ctrl, Impulse(impulse_Ns), record_dt=ctrl.period_s)
            us.extend(traj.info["solve_us"][:-1])
            fallbacks += int(traj.info["fallback"][:-1].sum())
        name = f"clqr[{backend}] ({fallbacks} fallbacks)"
        lines.append(summary(name, list(np.asarray(us) * 1e-6), 1e-6, "us"))
    return lines


def main(repeats: int = 7) -> None:
    jit = "on" if rollout.jit_enabled() else "off"
    print(f"JIT: {jit} (BALANCE_LAB_JIT=0 to compare with CasADi's virtual machine)")
    for line in bench_simulator(repeats):
        print(line)
    for line in bench_controllers():
        print(line)
    for line in bench_clqr_backends():
        print(line)
    for line in bench_nmpc_rt():
        print(line)


def bench_nmpc_rt(
    repeats: int = 1,
    impulse_Ns: float = 24.0,
    qp_solvers: tuple[str, ...] = ("hpipm", "qrqp", "osqp"),
    t_final: float = 1.0,
    **params,
) -> list[str]:
    """Per-sample solve time of ``nmpc_rt`` for each QP back-end side by side: info
    ``solve_us`` (wall time of the whole optimisation of a ``control`` call) and
    ``solve_cpu_us`` (its thread's CPU time, which other processes on a shared machine
    inflate less), median, p95, p99 and max over ``repeats`` closed-loop trials of an
    ``impulse_Ns`` push, ``t_final`` long (the first second holds the hard QPs, and
    qrqp takes ~0.1 s a QP), with a one-period measurement delay (the lab's charge for
    computing latency) that the controller predicts over (``delay_periods=1``); and
    how many samples fell back to the previous plan.  ``params`` go to the controller
    (e.g. ``period_s``, ``sqp_iterations``).  fatrop is left out by default: CasADi's
    interface to it prints its whole problem to the C stdout on every solve and its QP
    steps were wrong here."""
    import controllers
    from lab.imperfections import Sensing

    model = double_pendulum()
    lines = [
        f"nmpc_rt per-sample solve time (info solve_us), {impulse_Ns:g} Ns push, one-period "
        f"measurement delay, {t_final:g} s x {repeats}; {params or 'defaults'}"
    ]
    for solver in qp_solvers:
        ctrl = controllers.make(
            "nmpc_rt", model, qp_solver=solver, **{"delay_periods": 1, **params}
        )
        sensing = Sensing(delay_s=ctrl.period_s)
        us, cpu, fallbacks, lost = [], [], 0, 0
        for _ in range(repeats):
            traj = simulate(
                model,
                ctrl,
                Impulse(impulse_Ns),
                t_final=t_final,
                sensing=sensing,
                record_dt=ctrl.period_s,
            )
            # recorded once per control period; the last record repeats the last sample
            us.extend(traj.info["solve_us"][:-1])
            cpu.extend(traj.info["solve_cpu_us"][:-1])
            fallbacks += int(traj.info["fallback"][:-1].sum())
            # a short trial may end before rest: only a failure on the way counts
            lost += traj.failure is not None and traj.failure_time < t_final
        for label, vals in (("wall", us), ("cpu", cpu)):
            s = np.asarray(vals)
            p50, p95, p99 = np.percentile(s, [50, 95, 99])
            lines.append(
                f"nmpc_rt[{solver}] {1e3 * ctrl.period_s:g} ms period, {label:>4} us: median "
                f"{p50:7.0f}   p95 {p95:7.0f}   p99 {p99:7.0f}   max {s.max():7.0f}   "
                f"n={len(s)}   fallbacks {fallbacks}   lost {lost}/{repeats}"
            )
    return lines
