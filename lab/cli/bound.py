"""``balance-lab bound``: the recoverability bound (:mod:`lab.analysis.bound`) from the
command line."""

from __future__ import annotations

from lab.analysis.bound import (
    DEFAULT_DEGREE,
    DEFAULT_HORIZON_S,
    DEFAULT_INTERVALS,
    recoverability_bound,
)
from lab.analysis.references import RigidPendulum
from lab.core.models import MODEL_ALIASES, make_model, parse_model
from lab.core.params import HIP_TORQUE_LIMIT_NM


def _cli(args) -> int:
    model = make_model(*parse_model(args.model))
    kw = program_kwargs(args)
    grids = [args.intervals] if not args.refine else [args.intervals * 2**i for i in range(4)]
    res = None
    for n in grids:
        res = recoverability_bound(model, intervals=n, warm_start=res, **kw)
        if args.refine:
            print(
                f"intervals {n:4d}  degree {args.degree}  bound {res.impulse_Ns:8.3f} N s  "
                f"({res.wall_time_s:.1f} s, {res.status})"
            )
    print(res.summary())
    if args.hip_locked:
        rp = RigidPendulum.from_model(model)
        d = args.foot[1]
        print(
            f"analytic (rigid pendulum): linearized {rp.linear_impulse(d):.3f} N s, "
            f"linearized over {args.horizon:g} s {rp.linear_impulse(d, args.horizon):.3f} N s, "
            f"exact nonlinear {rp.nonlinear_impulse(d):.3f} N s"
        )
    print(f"{res.impulse_Ns:.3f}")
    return 0 if res.success else 1


def add_cli(subparsers) -> None:
    """Add ``balance-lab bound`` to an argparse ``subparsers``."""
    p = subparsers.add_parser(
        "bound",
        help="the largest impulse any controller could recover from (one NLP, IPOPT)",
        description=(
            "Solve the recoverability bound (lab.analysis.bound). "
            "The last line printed is the bound in N s."
        ),
    )
    add_program_arguments(p)
    p.add_argument(
        "--refine",
        action="store_true",
        help="also solve on 2x, 4x, 8x the intervals and print the table",
    )
    p.set_defaults(func=_cli)


def add_program_arguments(p) -> None:
    """The options of the bound's program, shared by ``bound`` and ``kernel``: the
    model, the ground (foot, friction), the limits and the grid."""
    p.add_argument(
        "--model",
        default="fig4",
        metavar="SPEC",
        help=f"{', '.join(MODEL_ALIASES)} (default fig4), or BUILDER[:k=v,...]",
    )
    p.add_argument(
        "--friction",
        type=float,
        default=None,
        metavar="MU",
        help="Coulomb friction coefficient (default: unlimited)",
    )
    p.add_argument(
        "--foot",
        type=float,
        nargs=2,
        default=(-0.1, 0.1),
        metavar=("LO", "HI"),
        help="foot extent [m] about the ankle (default -0.1 0.1)",
    )
    p.add_argument(
        "--hip-limit",
        type=float,
        default=HIP_TORQUE_LIMIT_NM,
        metavar="NM",
        help=f"hip torque limit [N m] (default {HIP_TORQUE_LIMIT_NM:g}; <= 0: none)",
    )
    p.add_argument(
        "--hip-range",
        type=float,
        default=None,
        metavar="RAD",
        help="hip angle range +-RAD (default: the failure criteria's pi/2)",
    )
    p.add_argument("--hip-locked", action="store_true", help="weld the hip at zero")
    p.add_argument("--horizon", type=float, default=DEFAULT_HORIZON_S, metavar="S")
    p.add_argument("--intervals", type=int, default=DEFAULT_INTERVALS, metavar="N")
    p.add_argument("--degree", type=int, default=DEFAULT_DEGREE, metavar="P")


def program_kwargs(args) -> dict:
    """The keywords of :func:`recoverability_bound` and :func:`lab.kernel_ray` that
    :func:`add_program_arguments` read (all but the grid's ``intervals``)."""
    kw = dict(
        foot=tuple(args.foot),
        friction=args.friction,
        torque_limit_Nm=None if args.hip_limit <= 0 else args.hip_limit,
        hip_locked=args.hip_locked,
        horizon_s=args.horizon,
        degree=args.degree,
    )
    if args.hip_range is not None:
        kw["joint_range_rad"] = [None, (-args.hip_range, args.hip_range)]
    return kw
