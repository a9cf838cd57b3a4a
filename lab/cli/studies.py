"""``balance-lab run``, ``list``, ``max-impulse`` and ``new-study``: the declared studies."""

from __future__ import annotations

import argparse
import math
import sys

import pandas as pd

from lab.core.models import ROBOTS, parse_assignments, parse_model
from lab.sim.engines import ENGINES


def _list(args) -> int:
    from pathlib import Path

    import controllers
    from lab.engine import python_study as P
    from lab.engine import study as S

    controllers.load_plugins(args.plugin or ())
    entries = [(n, n) for n in S.available()]  # (label, what S.load takes)
    for folder in args.studies or ():
        d = Path(folder)
        if not d.is_dir():
            raise ValueError(f"--studies = {folder!r} is not allowed: it must be a folder")
        entries += [(str(p), p) for p in sorted(d.glob("*.toml"))]
    loaded = []
    for label, src in entries:
        try:
            st = S.load(src)
            controllers.load_plugins(st.plugins)
            loaded.append((label, st, None))
        except ValueError as err:
            loaded.append((label, None, err))
    print("studies:")
    width = max((len(n) for n, _, _ in loaded), default=0)
    registered = set(controllers.available())
    for n, st, err in loaded:
        if st is None:
            print(f"  {n:<{width}}  (invalid: {err})")
            continue
        missing = sorted({c.name for c in st.controllers} - registered)
        flag = f"  [needs {', '.join(missing)}: not registered]" if missing else ""
        print(f"  {n:<{width}}  {st.kind:<6}  {st.title}{flag}")
    for n in P.available():
        print(f"  {n:<{width}}  python  {P.load(n).title}  ({P.PY_STUDIES[n]})")
    from lab.engine import atlas

    for n in atlas.available():
        print(f"  {n:<{width}}  atlas   {atlas.load(n).title}")
    print("controllers:")
    for name in controllers.available():
        params = ", ".join(f"{k}={v!r}" for k, v in controllers.parameters(name).items())
        print(f"  {name:<8}  {params}")
    return 0


def _print_table(df, stream=None) -> None:
    """``df`` for the terminal; a missing number (NaN: e.g. no paper number for that
    controller) is an empty cell, not ``nan``."""
    from tabulate import tabulate

    shown = df.astype(object).where(df.notna(), None)
    print(
        tabulate(
            shown, headers="keys", tablefmt="simple", showindex=False, floatfmt=".4g", missingval=""
        ),
        file=stream or sys.stdout,
    )


def _cli_plugins(args) -> tuple[str, ...]:
    """``--plugin`` values, imported here and resolved (paths made absolute) so that
    they can travel to the workers in every case description."""
    import controllers

    return tuple(controllers.load_plugins(args.plugin or ()))


def _run(args) -> int:
    import dataclasses

    from lab import run
    from lab.engine import python_study as P
    from lab.engine import runner
    from lab.engine import study as S
    from lab.reports import export

    plugins = _cli_plugins(args)

    names = args.studies or [n for n in S.available() + P.available() if n.startswith("paper-")]
    studies, errors = [], []
    for n in names:
        try:
            # loaded and checked once, whatever its kind: the schema's and the controllers'
            # mistakes together (the --plugin modules are imported already, so they count)
            st = runner.load(n)
            if isinstance(st, S.Study) and plugins:  # travel to the workers with its cases
                extra = tuple(p for p in plugins if p not in st.plugins)
                st = dataclasses.replace(st, plugins=st.plugins + extra)
            studies.append(st)
        except ValueError as err:
            errors.append(str(err))
    for e in errors:
        print(f"balance-lab: error: {e}", file=sys.stderr)
    if not studies:
        return 2
    if errors and not args.quiet:
        print(f"running the other {len(studies)} studies", file=sys.stderr)
    results, stats = run.run_and_write(
        studies,
        out=args.out,
        jobs=args.jobs,
        scheduler=args.scheduler,
        progress=not args.quiet,
        latex=True if args.latex else None,
        retry_errors=args.retry_errors,
    )
    for st in studies:
        res = results[st.name]
        print(f"\n{st.name}: {st.title}")
        _print_table(export.summary(res))
        for note in res.notes:
            print(f"note: {note}")
        table = res.table
        n_err = int((table["error"].fillna("") != "").sum()) if "error" in table else 0
        if n_err:
            print(f"{n_err} row(s) with errors: see the error column")
        print(f"-> {args.out}/{st.name}/")
    print(
        f"\n{stats.computed} cases computed, {stats.from_store} from the store "
        f"({stats.store}), {stats.errors} errors; {stats.wall_s:.1f} s wall on {stats.executor}"
    )
    for e in errors:
        print(f"balance-lab: error: {e}", file=sys.stderr)
    return 2 if errors else 0


def _max_impulse(args) -> int:
    from lab.engine import runner
    from lab.engine import study as S

    builder, model_params = parse_model(args.model)
    if builder in ROBOTS:
        return _max_impulse_robot(args, builder, model_params)
    data = {
        "study": {
            "name": f"max-impulse-{args.controller}",
            "title": f"largest survivable impulse of {args.controller}",
        }
        | ({"plugins": list(_cli_plugins(args))} if args.plugin else {}),
        "model": {"builder": builder, "params": model_params},
        "disturbance": {"kind": "impulse", "link": args.link, "at_frac": args.at_frac},
        "failure": {"foot_m": list(args.foot)}
        | ({} if args.friction is None else {"friction": args.friction}),
        "search": {
            "low_Ns": args.low,
            "high_Ns": args.high,
            "resolution_Ns": args.resolution,
            "probes": args.probes,
        },
        "controller": [
            {"name": args.controller, "params": parse_assignments(args.param, "--param")}
        ],
    }
    if args.latency is not None:
        data["timing"] = {"latency": _latency_arg(args.latency)}
    if args.engine != "lab":  # the lab's engine is the default: its cases stay the same
        data["simulation"] = {"engine": args.engine}
    st = S.from_dict(data, file="(command line)", runnable=True)
    results, stats = runner.execute(
        [st],
        out=args.out,
        jobs=args.jobs,
        scheduler=args.scheduler,
        progress=not args.quiet,
    )
    res = results[st.name]
    row = res.table.iloc[0]
    if not args.quiet:
        cols = ["controller", "max_impulse_Ns", "first_failure_Ns", "first_failure", "monotone"]
        if args.latency is not None:
            cols += ["latency", "period_us", "solve_us_p99", "overruns", "realtime"]
        _print_table(res.table[cols])
        for note in res.notes:
            print(f"note: {note}")
        print(f"{stats.computed} cases computed, {stats.from_store} from the store")
    if row["outcome"] != "bracketed":
        print(f"note: {row['outcome']}", file=sys.stderr)
    if not row["monotone"]:
        print(
            f"note: survival not monotone: survived {row['non_monotone_Ns']} N s", file=sys.stderr
        )
    value = float(row["max_impulse_Ns"])
    print("nan" if math.isnan(value) else f"{value:g}")
    return 0 if row["outcome"] == "bracketed" else 1


def _max_impulse_robot(args, builder: str, model_params: dict) -> int:
    """``max-impulse CONTROLLER --model talos``: the bisection of ``humanoid-fig6`` (a
    force pulse at the torso, the physics verdict, ``--resolution``) with the registry's
    controller as the template of the whole-body controller (``controllers.make``)."""
    import controllers
    from lab.core.models import make_model
    from studies import humanoid_fig6 as H

    if args.engine != "mujoco" and args.engine != "lab":
        raise ValueError(f"--engine {args.engine!r} is not allowed for {builder!r}: "
                         "it runs on mujoco")  # fmt: skip
    if args.latency not in (None, "ideal"):
        raise ValueError(f"--latency {args.latency!r} is not allowed for {builder!r}: its "
                         "trial loop applies each command at its own sample")  # fmt: skip
    robot = make_model(builder, model_params)
    ctrl = controllers.make(args.controller, robot, **parse_assignments(args.param, "--param"))
    res = H.robot_max_impulse(robot, ctrl, 1, args.high, args.resolution)
    cols = ("max_impulse_Ns", "first_failure_Ns", "first_failure", "solve_us_p99", "realtime")
    table = pd.DataFrame([{"controller": args.controller, **{c: res[c] for c in cols}}])
    if not args.quiet:
        _print_table(table)
    value = float(res["max_impulse_Ns"])
    print("nan" if math.isnan(value) else f"{value:g}")
    return 0 if math.isfinite(value) and math.isfinite(res["first_failure_Ns"]) else 1


def _latency_arg(text: str) -> str | float:
    """``--latency``: ``ideal``, ``one_period`` or seconds (checked by the study loader)."""
    try:
        return float(text)
    except ValueError:
        return text


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="results", metavar="DIR", help="results folder (results/)")
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        metavar="N",
        help="worker processes (default: the number of cores; 1: in this process)",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="run on a Dask distributed cluster (e.g. tcp://host:8786); needs the "
        "'distributed' extra",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _plugin_flag(p)


def _plugin_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--plugin",
        action="append",
        metavar="MODULE_OR_FILE",
        help="import a module or a .py file that registers controllers, here and in every "
        "worker (repeat)",
    )


def add_cli(sub) -> None:
    run = sub.add_parser(
        "run",
        help="run declared studies (default: every paper-* study)",
        description="Run studies (names from studies/*.toml or paths to TOML files). "
        "Finished cases are stored in DIR/cases.sqlite; running again resumes.",
    )
    run.add_argument("studies", nargs="*", metavar="STUDY")
    _common(run)
    run.add_argument("--latex", action="store_true", help="also write table.tex")
    run.add_argument(
        "--retry-errors", action="store_true", help="run again the cases stored with an error"
    )
    run.set_defaults(func=_run)

    mi = sub.add_parser(
        "max-impulse",
        help="the largest impulse one controller survives (the number is the last line)",
        description="Bisection for the largest survivable impulse at the middle of the top "
        "link (by default), assuming survival is monotone in the impulse; coarse probes check "
        "that.  The last line printed is the number in N s.",
    )
    mi.add_argument("controller", metavar="CONTROLLER")
    mi.add_argument(
        "--model",
        default="fig4",
        metavar="SPEC",
        help="fig4 (default), table2, biped, or BUILDER[:k=v,...] "
        "(e.g. double_pendulum:m1=30,m2=40)",
    )
    mi.add_argument(
        "--param", action="append", metavar="NAME=VALUE", help="controller parameter (repeat)"
    )
    mi.add_argument("--resolution", type=float, default=0.1, metavar="NS", help="[N s] (0.1)")
    mi.add_argument("--low", type=float, default=0.0, metavar="NS", help="[N s] bracket (0)")
    # The defaults are paper-fig6's, so its stored probes serve this command too.
    mi.add_argument("--high", type=float, default=30.0, metavar="NS", help="[N s] bracket (30)")
    mi.add_argument("--probes", type=int, default=7, help="coarse probes (7)")
    mi.add_argument("--link", type=int, default=-1, help="pushed link (-1: the top one)")
    mi.add_argument("--at-frac", type=float, default=0.5, help="point along the link (0.5)")
    mi.add_argument("--foot", type=float, nargs=2, default=(-0.1, 0.1), metavar=("LO", "HI"))
    mi.add_argument(
        "--friction",
        type=float,
        default=None,
        metavar="MU",
        help="Coulomb coefficient of the ground: slipping fails the trial (none)",
    )
    mi.add_argument(
        "--latency",
        default=None,
        metavar="MODEL",
        help="timing model: ideal (the paper's, default), one_period (each command acts one "
        "control period after its sample; continuous controllers sampled at 1 kHz), or a "
        "latency in seconds; adds the real-time columns",
    )
    mi.add_argument(
        "--engine",
        default="lab",
        choices=tuple(ENGINES),
        help="simulation engine ([simulation] engine): lab (the lab's compiled RK4 with the "
        "paper's foot rule, default) or mujoco (the chain on a box foot)",
    )
    _common(mi)
    mi.set_defaults(func=_max_impulse)

    ls = sub.add_parser("list", help="list studies and controllers")
    ls.add_argument(
        "--studies",
        action="append",
        metavar="DIR",
        help="also list the studies (*.toml) in DIR (repeat)",
    )
    _plugin_flag(ls)
    ls.set_defaults(func=_list)

    new = sub.add_parser(
        "new-study",
        help="write NAME.toml: a commented study template covering the schema",
        description="Write a new study file from a commented template (every table of the "
        "schema, with its defaults); edit it, then `balance-lab run NAME.toml`.",
    )
    new.add_argument("name", metavar="NAME", help="the study's name (and file stem)")
    new.add_argument("--dir", default=".", metavar="DIR", help="where to write it (.)")
    new.set_defaults(func=_new_study)


def _new_study(args) -> int:
    import re
    from pathlib import Path

    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", args.name):
        raise ValueError(
            f"NAME = {args.name!r} is not allowed: letters, digits, '-', '_' and '.', "
            "starting with a letter or digit"
        )
    name = args.name.removesuffix(".toml")
    path = Path(args.dir) / f"{name}.toml"
    if path.exists():
        raise ValueError(f"NAME = {args.name!r}: {str(path)!r} exists already; not overwritten")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(STUDY_TEMPLATE.replace("{name}", name))
    print(f"wrote {path}: edit it, then `balance-lab run {path}`")
    return 0


# The template of `balance-lab new-study`: loads as it is (tests/test_plugins.py), a
# small grid study of copr on the Fig. 4 model, every other key of the schema
# commented out with its default.  {name} is the study's name.
STUDY_TEMPLATE = """\
# A balance-lab study (docs/study-schema.md has every key).  Run it with
#   balance-lab run {name}.toml
# Unknown keys and bad values are errors naming the key and this file.

[study]
name = "{name}"
title = "{name}: copr against a few pushes"
description = \"\"\"
What this study asks, and which figure or claim it reproduces or extends.
\"\"\"
# plugins = ["my_controllers"]   # modules or .py files (relative to this file) that
#                                # register controllers; imported in every worker

# The model: "double_pendulum" (the Fig. 4 model by default) or "planar_biped".
[model]
builder = "double_pendulum"
params = { m1 = 35.0, m2 = 35.0, L1 = 1.0, L2 = 1.0 }   # m1, m2, L1, L2, c1, c2, I1, I2

# The lab's standard trial: 5 s of RK4 at 0.1 ms, recorded every 1 ms.
[simulation]
t_final_s = 5.0      # another value needs `note`: it changes what counts as a failure
dt_s = 1e-4
record_dt_s = 1e-3
# note = ""

# When a trial is lost (the defaults shown).
[failure]
foot_m = [-0.1, 0.1]            # the paper's CoP interval [m]
# cop_tol_m = 1e-3
# min_normal_N = 0.0
# max_joint_rad = 1.5707963267948966
# torso_above_horizontal = true
# rest_angle_rad = 0.05
# rest_rate_rads = 0.1
# friction = 0.6                # Coulomb coefficient: slipping fails the trial (absent: none)

# The push: an impulse at the middle of the top link at t = 0.
[disturbance]
kind = "impulse"                # or "push": force_N x duration_s, every pair a case
link = -1
at_frac = 0.5
t_s = 0.0
impulse_Ns = [5.0, 10.0, 15.0]  # or { start = 0.0, stop = 20.0, step = 5.0 }; not with [search]
# force_N = [100.0]; duration_s = [0.1]     # kind = "push"
# points = [[0, 1.0], [1, 0.5]]             # several (link, at_frac)
# directions = [1, -1]                      # 1 from behind, -1 from the front

# Instead of impulse_Ns: the largest survivable impulse, by bisection.
# [search]
# low_Ns = 0.0
# high_Ns = 30.0
# resolution_Ns = 0.1
# probes = 7

# The physical limit beside the controllers (a [search] study).
# [bound]
# enabled = false
# params = {}

# The timing model (docs/realtime.md): "ideal" (the paper's), "one_period" or seconds;
# with [timing] the table gains the real-time columns.
# [timing]
# latency = "ideal"
# exclusive = []                # controllers whose trials run alone, first, for their timing

# Imperfections: defaults in [sensing], [actuation], [plant], one case per entry.
# [sensing]                     # keywords of lab.Sensing (noise_q_rad, delay_s, ...)
# [actuation]                   # keywords of lab.Actuation (lag_s, torque_limit_Nm, ...)
# [plant]                       # mass, length, com: fractions; seed
# [[imperfection]]
# name = "delay 10 ms"
# sensing = { delay_s = 0.01 }
# seeds = []

# One entry per controller (`balance-lab list` shows each one's parameters).
[[controller]]
name = "copr"
# variant = "default"           # a label; default: the params as k=v
# params = { k_CoP = 100.0 }
# paper = "copr"                # the paper's number for it (data/paper.toml)
# sweep = { k_CoP = [50.0, 100.0] }   # one variant per combination

[output]
# trajectories = false
# trajectory_dt_s = 0.01
# latex = false
plots = []                      # "bars", "response", "compare", "sweep", "push_map",
                                # "ranking", "animation"
"""
