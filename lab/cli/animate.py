"""``balance-lab animate``: stick-figure GIFs (:mod:`lab.reports.animate`)."""

from __future__ import annotations

from lab.reports.animate import FIGURES, OUT_DIR, animate


def _cli(args) -> int:
    path = animate(args.target, args.out, args.fps, args.speed, args.t_end)
    if path is None:
        return 1
    print(f"wrote {path}")
    return 0


def add_cli(subparsers) -> None:
    """``balance-lab animate STUDY|FIGURE [--out DIR] [--fps N] [--speed X] [--t-end S]``."""
    p = subparsers.add_parser(
        "animate",
        help="stick-figure GIF of a figure (fig7, fig8, fig13-14, fig15) or a grid study",
        description=animate.__doc__,
    )
    p.add_argument("target", help=f"one of {', '.join(FIGURES)}, or a study name or .toml path")
    p.add_argument("--out", default=str(OUT_DIR), help="output folder [results/animations]")
    p.add_argument("--fps", type=float, default=20.0, help="GIF frames per second [20]")
    p.add_argument("--speed", type=float, default=0.5, help="simulated s per GIF s [0.5]")
    p.add_argument("--t-end", type=float, default=3.0, help="simulated time shown [3 s]")
    p.set_defaults(func=_cli)
