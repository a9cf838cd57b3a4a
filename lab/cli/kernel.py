"""``balance-lab kernel``: the recoverable-state kernel along one ray
(:func:`lab.analysis.kernel.kernel_ray`) from the command line."""

from __future__ import annotations

import math

from lab.analysis.kernel import SLICES, kernel_ray, slice_direction
from lab.cli.bound import add_program_arguments, program_kwargs
from lab.core.models import make_model, parse_model


def bench_neighbours(model, slice_name: str, rays: int, count: int, **kw) -> list[str]:
    """Time ``count`` neighbouring rays of ``rays`` over the circle, each warm-started
    from the previous ray's solution (the first one cold); nothing asserted, printed.
    The load average is printed beside (the machine may be shared)."""
    import os
    import time

    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    lines = [f"kernel rays, {slice_name} slice, {rays} rays over the circle, {kw}"]
    lines.append(f"  load average {load} on {os.cpu_count()} cores")
    prev = None
    for i in range(count):
        angle = 2 * math.pi * i / rays
        t0, c0 = time.perf_counter(), time.process_time()
        res = kernel_ray(model, slice_direction(model, slice_name, angle), warm_start=prev, **kw)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        start = "cold" if prev is None else f"warm: {res.options['start']}"
        lines.append(
            f"  ray {i:2d} at {math.degrees(angle):5.1f} deg: s = {res.scale:.4f}, "
            f"{wall:5.2f} s wall, {cpu:5.2f} s CPU ({start}), {res.iterations} iterations, "
            f"{res.status}"
        )
        prev = res
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    lines.append(f"  load average {load}")
    return lines


def _cli(args) -> int:
    model = make_model(*parse_model(args.model))
    if args.bench:
        kw = dict(intervals=args.intervals, hip_locked=args.hip_locked, foot=tuple(args.foot))
        for line in bench_neighbours(model, args.slice, 36, args.bench, **kw):
            print(line, flush=True)
        return 0
    if args.direction is not None:
        direction = args.direction
    else:
        direction = slice_direction(model, args.slice, math.radians(args.angle), tuple(args.foot))
    res = kernel_ray(model, direction, intervals=args.intervals, **program_kwargs(args))
    print(res.summary())
    print(f"{res.scale:.6g}")
    return 0 if res.success else 1


def add_cli(subparsers) -> None:
    """Add ``balance-lab kernel`` to an argparse ``subparsers``."""
    p = subparsers.add_parser(
        "kernel",
        help="the largest recoverable start state along a ray of the state space (IPOPT)",
        description=(
            "Solve the kernel along one ray (lab.analysis.kernel): the largest s with the "
            "start state s * direction recoverable. The last line printed is s."
        ),
    )
    add_program_arguments(p)
    p.add_argument(
        "--slice",
        default="push",
        choices=SLICES,
        help="push: (v_ankle, v_hip) [rad/s]; lean: (ankle angle, rate) scaled (default push)",
    )
    p.add_argument(
        "--angle",
        type=float,
        default=45.0,
        metavar="DEG",
        help="the ray's angle in the slice [degrees] (default 45: the torso-middle push)",
    )
    p.add_argument(
        "--direction",
        type=float,
        nargs="+",
        default=None,
        metavar="X",
        help="a direction [q; v] in the state space instead of --slice/--angle",
    )
    p.add_argument(
        "--bench",
        type=int,
        default=0,
        metavar="K",
        help="benchmark: time K neighbouring rays of 36 in --slice, each warm-started",
    )
    p.set_defaults(func=_cli)
