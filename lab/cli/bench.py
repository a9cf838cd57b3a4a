"""Benchmarks (``balance-lab bench``): medians and spread over repeated runs, the
alternatives side by side in one run, since these machines are noisy.

Not timed tests: nothing here asserts a time.  It prints.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from lab.core.disturbances import Impulse
from lab.core.jit import jit_enabled
from lab.core.models import double_pendulum
from lab.sim import rollout
from lab.sim.simulate import simulate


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


def bench_mujoco(repeats: int = 7, t_final: float = 5.0, dts=(2e-4, 1e-4)) -> list[str]:
    """A 5 s trial of the double pendulum (lqr, a 10 N s pulse of 5 ms) in MuJoCo on
    the box foot beside the same trial in the lab engine, at each step of ``dts``."""
    import controllers
    from lab.core.contact import Contact
    from lab.core.failure import FailureCriteria
    from lab.sim.engines import mujoco
    from lab.sim.imperfections import Actuation, Sensing
    from lab.sim.trial import Trial

    model = double_pendulum()
    ctrl = controllers.make("lqr", model)
    pulse = Impulse(10.0, pulse_s=0.005)
    lines = [f"MuJoCo beside the lab engine, double pendulum, lqr, {t_final} s"]
    for dt in dts:
        n = int(round(t_final / dt))
        trial = Trial(
            model=model,
            controller=ctrl,
            disturbances=(pulse,),
            t_final=t_final,
            dt=dt,
            n_steps=n,
            x0=np.zeros(model.nx),
            criteria=FailureCriteria(),
            record_dt=1e-3,
            sensing=Sensing(),
            actuation=Actuation(),
            latency="ideal",
            stop_on_failure=False,
            engine="mujoco",
            contact=Contact(),
        )
        mujoco.run(trial)  # compile once
        simulate(model, ctrl, pulse, t_final=t_final, dt=dt)
        lines.append(
            summary(
                f"lqr, dt = {dt:g} s: mujoco (box foot)",
                timed(lambda t=trial: mujoco.run(t), repeats),
            )
        )
        lines.append(
            summary(
                f"lqr, dt = {dt:g} s: lab (compiled RK4)",
                timed(lambda d=dt: simulate(model, ctrl, pulse, t_final=t_final, dt=d), repeats),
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


def per_sample_solve_us(traj, period_s: float) -> np.ndarray:
    """[us] the measured solve time of each control sample of a trial: ``solve_us``, or
    for a planner that reports ``solve_s``, its plans (the samples that solved)."""
    per = max(1, int(round(period_s / traj.meta["record_dt"])))
    if "solve_us" in traj.info:
        return np.asarray(traj.info["solve_us"][:-1:per], dtype=float)
    s = np.asarray(traj.info.get("solve_s", np.zeros(0))[:-1:per], dtype=float) * 1e6
    return s[s > 0]


def solve_time_row(name: str, us, period_s: float, budget_s: float) -> str:
    """One row of the real-time table: median, p95, p99, max of the per-sample solve
    time [us], the period and the overruns of ``budget_s``."""
    us = np.asarray(us, dtype=float)
    us = us[np.isfinite(us)]
    if not us.size:
        return f"{name:<34} no solve time reported"
    p50, p95, p99 = np.percentile(us, [50, 95, 99])
    over = int(np.sum(us > budget_s * 1e6))
    return (
        f"{name:<34} {p50:11.0f} {p95:11.0f} {p99:11.0f} {us.max():11.0f} "
        f"{period_s * 1e6:10.0f} {over:5d}/{us.size:<6d}"
    )


# (label, controller, parameters, trials): the sampled controllers timed side by side
# under one-period latency; a real-time controller adds its own rows here.
REALTIME_ROWS: list[tuple[str, str, dict, int]] = [
    ("clqr (osqp, 1.0 s lookahead)", "clqr", {}, 3),
    ("nmpc_rt (hpipm, 2 SQP, 16 int.)", "nmpc_rt", {"delay_periods": 1, "intervals": 16}, 1),
    ("nmpc (offline planner, its plans)", "nmpc", {}, 1),
]


def bench_realtime(impulse_Ns: float = 17.0, rows=None) -> list[str]:
    """Per-sample solve time (median, p95, p99, max) of the sampled controllers side by
    side, over closed-loop ``impulse_Ns`` trials with ``"one_period"`` latency, with
    the overruns of the one-period budget (:func:`lab.sim.imperfections.latency_budget_s`)."""
    import controllers
    from lab.sim.imperfections import latency_budget_s

    model = double_pendulum()
    lines = [
        f"per-sample solve time [us], closed-loop {impulse_Ns:g} Ns trials, one_period latency",
        f"{'controller':<34} {'median':>11} {'p95':>11} {'p99':>11} {'max':>11} "
        f"{'period':>10} overruns",
    ]
    for label, name, params, trials in REALTIME_ROWS if rows is None else rows:
        if name not in controllers.available():
            lines.append(f"{label:<34} not registered")
            continue
        us: list[float] = []
        for _ in range(trials):
            ctrl = controllers.make(name, model, **params)
            traj = simulate(model, ctrl, Impulse(impulse_Ns), latency="one_period")
            us.extend(per_sample_solve_us(traj, ctrl.period_s))
        budget = latency_budget_s("one_period", ctrl.period_s)
        lines.append(solve_time_row(label, us, ctrl.period_s, budget))
    return lines


# (label, WholeBody parameters): the whole-body controller's alternatives, side by side
WHOLEBODY_ROWS: list[tuple[str, dict]] = [
    ("copr, every dof in the QP", {"template": "copr"}),
    ("copr, arms_outside_qp", {"template": "copr", "arms_outside_qp": True}),
    ("copr_hip, every dof in the QP", {"template": "copr_hip"}),
    ("copr_hip, qp_eps 1e-5", {"template": "copr_hip", "qp_eps": 1e-5}),
    ("lqr, every dof in the QP", {"template": "lqr"}),
]


def bench_wholebody(repeats: int = 3, t_final: float = 3.0, pushes=(0.0, 20.0)) -> list[str]:
    """TALOS under ``wholebody``: per-call time of the whole ``control()``
    (``solve_us``: the template state, the template, the QP's data, OSQP) pooled over
    ``repeats`` trials of ``t_final`` s, standing and with a forward pulse at the torso
    (10 ms, 0.2 s in), and each trial's wall time, for each row of
    :data:`WHOLEBODY_ROWS`; the rows alternate, trial by trial."""
    import controllers
    from lab.core.humanoid import TIMESTEP_S
    from lab.core.models import make_model

    try:
        robot = make_model("talos")
    except ValueError as exc:
        return [f"whole-body QP on TALOS: not run ({exc})"]
    lines = [
        f"whole-body controller on TALOS (1 kHz), {t_final:g} s trials x {repeats}: "
        "per-call solve_us [us] and wall time per trial [s]",
        f"{'alternative':<34} {'push':>6} {'median':>7} {'p90':>7} {'p99':>7} {'max':>7} "
        f"{'over 500':>9} {'wall median (min-max)':>22}",
    ]
    ctrls = {label: controllers.make("wholebody", robot, **params)
             for label, params in WHOLEBODY_ROWS}
    for push in pushes:
        dist = Impulse(push, t=0.2, link=-1, pulse_s=0.01) if push else None
        us = {label: [] for label in ctrls}
        walls = {label: [] for label in ctrls}
        for rep in range(repeats + 1):  # the first round compiles and warms up
            for label, ctrl in ctrls.items():
                start = time.perf_counter()
                traj = simulate(robot, ctrl, dist, t_final=t_final, dt=TIMESTEP_S,
                                engine="mujoco")
                if rep:
                    walls[label].append(time.perf_counter() - start)
                    us[label].extend(per_sample_solve_us(traj, ctrl.period_s))
        for label in ctrls:
            u = np.asarray(us[label])
            u = u[np.isfinite(u)]
            p50, p90, p99 = np.percentile(u, [50, 90, 99])
            w = np.asarray(walls[label])
            lines.append(
                f"{label:<34} {push:5.1f}N {p50:7.0f} {p90:7.0f} {p99:7.0f} {u.max():7.0f} "
                f"{int(np.sum(u > 500)):9d} {np.median(w):10.2f} ({w.min():.2f}-{w.max():.2f})"
            )
    return lines


def main(repeats: int = 7) -> None:
    jit = "on" if jit_enabled() else "off"
    print(f"JIT: {jit} (BALANCE_LAB_JIT=0 to compare with CasADi's virtual machine)")
    for line in bench_simulator(repeats):
        print(line)
    for line in bench_mujoco(repeats):
        print(line)
    for line in bench_controllers():
        print(line)
    for line in bench_clqr_backends():
        print(line)
    for line in bench_realtime():
        print(line)
    for line in bench_nmpc_rt():
        print(line)
    for line in bench_wholebody():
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
    from lab.sim.imperfections import Sensing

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


def bench_study(name: str, repeats: int = 5, jobs: int | None = None) -> list[str]:
    """Wall time of ``balance-lab run NAME`` from a cold results folder: each run a
    fresh process (its own imports, compiles and process pool) writing into a new
    empty folder, as a user waits for it; median and spread over ``repeats`` runs."""
    import subprocess
    import sys
    import tempfile

    cmd = [sys.executable, "-m", "lab", "run", name, "--quiet"]
    if jobs is not None:
        cmd += ["--jobs", str(int(jobs))]
    seconds = []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory(prefix="balance-lab-bench-") as out:
            t0 = time.perf_counter()
            done = subprocess.run([*cmd, "--out", out], capture_output=True, text=True)
            seconds.append(time.perf_counter() - t0)
        if done.returncode != 0:
            last = (done.stderr.strip().splitlines() or ["(no message)"])[-1]
            raise ValueError(f"study = {name!r}: `balance-lab run {name}` failed: {last}")
    label = f"balance-lab run {name}, cold results folder"
    return [
        label,
        summary("wall time", seconds, 1.0, "s")
        + "   (all: "
        + ", ".join(f"{t:.2f}" for t in sorted(seconds))
        + " s)",
    ]


def _bench(args) -> int:
    from lab.cli import bench

    if args.study:
        if args.repeats < 1:
            raise ValueError(f"--repeats = {args.repeats!r} is not allowed: it must be >= 1")
        for line in bench.bench_study(args.study, args.repeats, args.jobs):
            print(line)
        return 0
    bench.main(repeats=args.repeats)
    return 0


def add_cli(sub) -> None:
    b = sub.add_parser("bench", help="benchmarks: medians and spread, alternatives side by side")
    b.add_argument("--repeats", type=int, default=7)
    b.add_argument(
        "--study",
        metavar="NAME",
        help="instead: time `balance-lab run NAME` from a cold results folder, each run a "
        "fresh process (e.g. paper-fig6)",
    )
    b.add_argument("--jobs", type=int, default=None, help="with --study: worker processes")
    b.set_defaults(func=_bench)
