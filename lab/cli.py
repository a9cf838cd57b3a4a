"""The ``balance-lab`` command (also ``python -m lab``).

    balance-lab run [STUDY ...]          the declared studies (default: every paper-*)
    balance-lab list                     studies and controllers
    balance-lab max-impulse CONTROLLER   one controller's largest survivable impulse
    balance-lab bench                    benchmarks

More subcommands come from the modules in :data:`CLI_MODULES`, each exposing
``add_cli(subparsers)``: adding a subcommand is adding one line there.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
import tomllib

# Modules that add their own subcommands through ``add_cli(subparsers)``.  A module
# that does not exist (yet) is skipped; one that fails to import is skipped with a
# warning, so that it cannot take the other subcommands down with it.
CLI_MODULES: tuple[str, ...] = (
    "lab.bound",  # balance-lab bound
    "lab.human",  # balance-lab compare-human
    "lab.animate",  # balance-lab animate
)

MODEL_ALIASES = {
    "fig4": ("double_pendulum", {}),
    "table2": ("double_pendulum", {"m1": 25.0, "m2": 45.0, "L1": 0.9, "L2": 0.5}),
    "biped": ("planar_biped", {}),
}


def _bench(args) -> int:
    from lab import bench

    bench.main(repeats=args.repeats)
    return 0


def _list(args) -> int:
    import controllers
    from lab import study as S

    print("studies:")
    names = S.available()
    width = max((len(n) for n in names), default=0)
    registered = set(controllers.available())
    for n in names:
        try:
            st = S.load(n)
        except ValueError as err:
            print(f"  {n:<{width}}  (invalid: {err})")
            continue
        missing = sorted({c.name for c in st.controllers} - registered)
        flag = f"  [needs {', '.join(missing)}: not registered]" if missing else ""
        print(f"  {n:<{width}}  {st.kind:<6}  {st.title}{flag}")
    for n in sorted(PY_STUDIES):
        print(f"  {n:<{width}}  python  {PY_STUDIES[n]}")
    print("controllers:")
    for name in controllers.available():
        params = ", ".join(f"{k}={v!r}" for k, v in controllers.parameters(name).items())
        print(f"  {name:<8}  {params}")
    return 0


def _print_table(df, stream=sys.stdout) -> None:
    from tabulate import tabulate

    print(
        tabulate(df, headers="keys", tablefmt="simple", showindex=False, floatfmt=".4g"),
        file=stream,
    )


# Studies that the TOML schema cannot express (the biped's bent-knee start, recovery
# judged by the CM over the ankle, the push handed to the tracked model): a module
# with ``run(name) -> {"summary", ...}`` and ``plot(result, path)``.
PY_STUDIES = {
    "paper-fig13-14": "studies.model_tracking",
    "paper-fig15": "studies.model_tracking",
}


def _run_python_study(name: str, out: str) -> None:
    import importlib
    from pathlib import Path

    import pandas as pd

    from lab import export

    mod = importlib.import_module(PY_STUDIES[name])
    res = mod.run(name)
    folder = Path(out) / name
    folder.mkdir(parents=True, exist_ok=True)
    df = pd.DataFrame([{"study": name, **res["summary"]}])
    df.to_csv(folder / "table.csv", index=False)
    (folder / "table.md").write_text(f"# {res['title']}\n\n{export.to_markdown(df)}\n")
    mod.plot(res, folder / f"{name}.png")
    print(f"\n{name}: {res['title']}")
    _print_table(df.drop(columns="study").T.reset_index().set_axis(["quantity", "value"], axis=1))
    print(f"-> {folder}/")


def _run(args) -> int:
    from lab import export, runner
    from lab import study as S

    names = args.studies or [n for n in S.available() if n.startswith("paper-")] + sorted(
        PY_STUDIES
    )
    py_names = [n for n in names if n in PY_STUDIES]
    names = [n for n in names if n not in PY_STUDIES]
    studies, errors = [], []
    for n in names:
        try:
            st = S.load(n)
            S.check_runnable(st)
            studies.append(st)
        except ValueError as err:
            errors.append(str(err))
    for e in errors:
        print(f"balance-lab: error: {e}", file=sys.stderr)
    for n in py_names:
        _run_python_study(n, args.out)
    if not studies:
        return 2 if errors or not py_names else 0
    if errors and not args.quiet:
        print(f"running the other {len(studies)} studies", file=sys.stderr)
    tables, stats = runner.run_studies(
        studies,
        out=args.out,
        jobs=args.jobs,
        scheduler=args.scheduler,
        progress=not args.quiet,
        latex=True if args.latex else None,
        retry_errors=args.retry_errors,
    )
    for st in studies:
        table = tables[st.name]
        print(f"\n{st.name}: {st.title}")
        _print_table(export.summary(table))
        for note in table.attrs.get("notes", []):
            print(f"note: {note}")
        n_err = int((table.get("error", "") != "").sum()) if "error" in table else 0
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


def parse_value(text: str):
    """A command-line value read as TOML (numbers, lists, booleans), else a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_assignments(items, what: str) -> dict:
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{what} {item!r} is not allowed: write NAME=VALUE")
        out[key.strip()] = parse_value(value.strip())
    return out


def parse_model(text: str) -> tuple[str, dict]:
    """``fig4``, ``table2``, ``biped``, or ``BUILDER[:k=v,...]``."""
    name, _, rest = text.partition(":")
    builder, params = MODEL_ALIASES.get(name, (name, {}))
    params = dict(params)
    params.update(parse_assignments([p for p in rest.split(",") if p], "--model parameter"))
    return builder, params


def _max_impulse(args) -> int:
    from lab import runner
    from lab import study as S

    builder, model_params = parse_model(args.model)
    data = {
        "study": {
            "name": f"max-impulse-{args.controller}",
            "title": f"largest survivable impulse of {args.controller}",
        },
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
    st = S.from_dict(data, file="(command line)")
    S.check_runnable(st)
    tables, stats = runner.run_studies(
        [st],
        out=args.out,
        jobs=args.jobs,
        scheduler=args.scheduler,
        progress=not args.quiet,
        write=False,
    )
    row = tables[st.name].iloc[0]
    if not args.quiet:
        _print_table(
            tables[st.name][
                ["controller", "max_impulse_Ns", "first_failure_Ns", "first_failure", "monotone"]
            ]
        )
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


def add_extension_commands(sub, modules=CLI_MODULES) -> list[str]:
    """Let each module in ``modules`` add its subcommands; return those that did."""
    added = []
    for name in modules:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name == name:
                continue  # not written yet
            print(f"balance-lab: warning: {name} skipped: {err}", file=sys.stderr)
            continue
        except Exception as err:  # noqa: BLE001 - another module's bug must not stop the CLI
            print(
                f"balance-lab: warning: {name} skipped: {type(err).__name__}: {err}",
                file=sys.stderr,
            )
            continue
        if hasattr(mod, "add_cli"):
            mod.add_cli(sub)
            added.append(name)
    return added


def build_parser(modules=CLI_MODULES) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="balance-lab",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True)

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
    _common(mi)
    mi.set_defaults(func=_max_impulse)

    ls = sub.add_parser("list", help="list studies and controllers")
    ls.set_defaults(func=_list)

    b = sub.add_parser("bench", help="benchmarks: medians and spread, alternatives side by side")
    b.add_argument("--repeats", type=int, default=7)
    b.set_defaults(func=_bench)

    add_extension_commands(sub, modules)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ValueError as err:
        print(f"balance-lab: error: {err}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `balance-lab list | head`: the reader left, say nothing
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
