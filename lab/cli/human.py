"""``balance-lab compare-human``: fit the push behind a recording
(:func:`lab.analysis.human.compare_human`)."""

from __future__ import annotations

from lab.analysis.human import EXAMPLE_CSV, compare_human


def _cli(args) -> int:
    fit = compare_human(args.file, baseline=args.baseline)
    if args.out:
        from lab.reports.plots import human_fit

        human_fit(fit, args.out)
    print(f"recording {args.file}: {fit.recording.t.size} samples, channels "
          f"{', '.join(fit.recording.channels)}")  # fmt: skip
    print(f"  push     {fit.force_N:8.2f} +- {fit.force_se_N:.2f} N")
    print(f"  duration {fit.duration_s:8.4f} +- {fit.duration_se_s:.4f} s")
    print(f"  impulse  {fit.impulse_Ns:8.3f} +- {fit.impulse_se_Ns:.3f} N s "
          f"(force-duration correlation {fit.correlation:+.4f})")  # fmt: skip
    for n, v in fit.rms.items():
        print(f"  fit error {n:<10} rms {v:.3g} (noise {fit.noise[n]:.3g})")
    print(f"  reduced chi-square {fit.reduced_chi2:.3f}, {fit.n_simulations} simulations")
    if args.out:
        print(f"  plot: {args.out}")
    return 0 if fit.success else 1


def add_cli(subparsers) -> None:
    """``balance-lab compare-human [FILE.csv] [--out PLOT.png] [--baseline]``."""
    p = subparsers.add_parser(
        "compare-human",
        help="fit the push behind a recording (t_s, ankle_rad, hip_rad[, cop_m])",
        description=compare_human.__doc__,
    )
    p.add_argument(
        "file",
        nargs="?",
        default=str(EXAMPLE_CSV),
        help="CSV recording; the format is in lab/analysis/human.py (default: the shipped "
        "synthetic example, data/human_example.csv)",
    )
    p.add_argument("--out", default=None, help="write a plot of recording, fit and error here")
    p.add_argument("--baseline", action="store_true", help="subtract the mean of rows with t_s < 0")
    p.set_defaults(func=_cli)
