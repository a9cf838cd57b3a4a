"""``balance-lab run``, ``list`` and ``max-impulse``: the declared studies."""

from __future__ import annotations

import argparse
import math
import sys

from lab.core.models import parse_assignments, parse_model


def _list(args) -> int:
    import controllers
    from lab.engine import study as S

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
    from lab.engine import atlas

    for n in atlas.available():
        print(f"  {n:<{width}}  atlas   {atlas.load(n).title}")
    print("controllers:")
    for name in controllers.available():
        params = ", ".join(f"{k}={v!r}" for k, v in controllers.parameters(name).items())
        print(f"  {name:<8}  {params}")
    return 0


def _print_table(df, stream=None) -> None:
    from tabulate import tabulate

    print(
        tabulate(df, headers="keys", tablefmt="simple", showindex=False, floatfmt=".4g"),
        file=stream or sys.stdout,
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

    from lab.reports import export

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


def _is_atlas(name: str) -> bool:
    from lab.engine import atlas

    return atlas.is_atlas(name)


def _run_atlas(name: str, args) -> None:
    """An atlas study (lab.engine.atlas): kernel rays and controllers' reach."""
    from lab import run
    from lab.engine import atlas

    spec = atlas.load(name)
    _, cover, stats = run.run_atlas(
        spec,
        out=args.out,
        jobs=args.jobs,
        scheduler=args.scheduler,
        progress=not args.quiet,
        retry_errors=args.retry_errors,
    )
    print(f"\n{spec.name}: {spec.title}")
    _print_table(cover)
    print(f"-> {args.out}/{spec.name}/")
    print(
        f"{stats.computed} cases computed, {stats.from_store} from the store "
        f"({stats.store}), {stats.errors} errors; {stats.wall_s:.1f} s wall on {stats.executor}"
    )


def _run(args) -> int:
    from lab import run
    from lab.engine import study as S
    from lab.reports import export

    names = args.studies or [n for n in S.available() if n.startswith("paper-")] + sorted(
        PY_STUDIES
    )
    py_names = [n for n in names if n in PY_STUDIES]
    names = [n for n in names if n not in PY_STUDIES]
    atlas_names = [n for n in names if _is_atlas(n)]
    names = [n for n in names if n not in atlas_names]
    for n in atlas_names:
        _run_atlas(n, args)
    if atlas_names and not names and not py_names:
        return 0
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
    tables, stats = run.run_studies(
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


def _max_impulse(args) -> int:
    from lab.engine import runner
    from lab.engine import study as S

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
    _common(mi)
    mi.set_defaults(func=_max_impulse)

    ls = sub.add_parser("list", help="list studies and controllers")
    ls.set_defaults(func=_list)
