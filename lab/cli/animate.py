"""``balance-lab animate``: stick-figure GIFs (:mod:`lab.reports.animate`).

The study behind the target (``paper-fig9`` for fig7, ``paper-fig5`` for fig8,
``paper-fig13-14`` / ``paper-fig15`` for the tracking figures, or the named grid
study) runs through the engine first, so its cases come from the results store when
they are there; the GIF is then drawn from the stored trajectories.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from lab.reports.animate import FIGURES, OUT_DIR, figure_key, render, study_of


def animate(
    target: str,
    out_dir=OUT_DIR,
    fps: float = 20.0,
    speed: float = 0.5,
    t_end: float = 3.0,
    results="results",
    jobs: int | None = None,
    progress: bool = False,
) -> Path | None:
    """The GIF of ``target``: one of :data:`lab.reports.animate.FIGURES` (or
    ``paper-fig7`` ...) or a grid study's name or path.  Its study runs through the
    engine with the store in ``results`` (resuming from it), then
    :func:`lab.reports.animate.render` draws the stored trajectories into ``out_dir``.
    Returns None, with a message, when fig7's ``clqr`` is not registered."""
    import controllers
    from lab.engine import python_study as P
    from lab.engine import runner
    from lab.engine import study as S
    from lab.engine.store import Store

    for name, value, lo in (("fps", fps, 0.0), ("speed", speed, 0.0), ("t_end", t_end, 0.0)):
        if not value > lo:
            raise ValueError(f"{name} = {value!r} is not allowed: it must be > {lo:g}")
    if figure_key(target) == "fig7" and "clqr" not in controllers.available():
        print("animate fig7: controller 'clqr' is not registered; Fig. 7 skipped")
        return None
    study = P.load_any(study_of(target))
    if study.kind == "search":
        raise ValueError(
            f"study {study.name!r} is a search study; animate needs a grid study (fixed "
            f"pushes) or one of the figures {', '.join(FIGURES)}"
        )
    if study.kind == "grid":
        S.check_runnable(study)
        if not study.output.trajectories:  # keep them for this run (other case keys)
            study = replace(study, output=replace(study.output, trajectories=True))
    tables, _ = runner.execute([study], out=results, jobs=jobs, progress=progress)
    with Store(results) as store:
        return render(target, study, tables[study.name], store, out_dir, fps, speed, t_end)


def _cli(args) -> int:
    path = animate(
        args.target,
        args.out,
        args.fps,
        args.speed,
        args.t_end,
        results=args.results,
        jobs=args.jobs,
        progress=not args.quiet,
    )
    if path is None:
        return 1
    print(f"wrote {path}")
    return 0


def add_cli(subparsers) -> None:
    """``balance-lab animate STUDY|FIGURE [--out DIR] [--fps N] [--speed X] [--t-end S]
    [--results DIR] [--jobs N] [--quiet]``."""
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
    p.add_argument(
        "--results",
        default="results",
        metavar="DIR",
        help="results folder whose case store the study resumes from [results]",
    )
    p.add_argument("--jobs", type=int, default=None, metavar="N", help="worker processes")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cli)
