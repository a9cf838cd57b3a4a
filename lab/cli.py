"""The ``balance-lab`` command (also ``python -m lab``)."""

from __future__ import annotations

import argparse
import sys


def _demo(args) -> int:
    import controllers
    from lab.disturbances import Impulse
    from lab.models import double_pendulum
    from lab.simulate import simulate

    model = double_pendulum()
    print("Fig. 4 double pendulum (35 kg, 35 kg, 1 m, 1 m), impulse at the torso middle")
    for name in controllers.available():
        for p in (5.0, 17.0, 23.0):
            tr = simulate(model, controllers.make(name, model), Impulse(p))
            outcome = (
                "recovered" if tr.recovered else f"failed: {tr.failure} at {tr.failure_time:.3f} s"
            )
            print(f"  {name:<8} {p:5.1f} Ns  peak |CoP| {abs(tr.cop).max():.3f} m  {outcome}")
    return 0


def _bench(args) -> int:
    from lab import bench

    bench.main(repeats=args.repeats)
    return 0


def _list(args) -> int:
    import controllers

    print("controllers:", ", ".join(controllers.available()))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="balance-lab", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the paper's comparison")
    run.set_defaults(func=_demo)
    b = sub.add_parser("bench", help="benchmarks: medians and spread, alternatives side by side")
    b.add_argument("--repeats", type=int, default=7)
    b.set_defaults(func=_bench)
    ls = sub.add_parser("list", help="list controllers")
    ls.set_defaults(func=_list)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ValueError as err:
        print(f"balance-lab: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
