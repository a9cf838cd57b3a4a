"""``balance-lab kernel``: the recoverable-state kernel along one ray
(:func:`lab.analysis.kernel.kernel_ray`) from the command line."""

from __future__ import annotations

import math

from lab.analysis.kernel import SLICES, iter_kernel_rays, kernel_ray, slice_direction
from lab.cli.bound import add_program_arguments, program_kwargs
from lab.core.models import make_model, parse_model


def bench_neighbours(model, slice_name: str, rays: int, count: int, **kw) -> list[str]:
    """Time the first ``count`` of ``rays`` rays over the circle as the atlas solves them
    (:func:`lab.analysis.kernel.iter_kernel_rays`: each from its neighbour where that
    is near and ``s`` did not turn steeply, the first one cold); nothing asserted,
    printed, CPU time beside wall time and the load average (the machine may be
    shared), then the median and the largest CPU time of the warm-started rays."""
    import os
    import time

    import numpy as np

    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    lines = [f"kernel rays, {slice_name} slice, {rays} rays over the circle, {kw}"]
    lines.append(f"  load average {load} on {os.cpu_count()} cores")
    dirs = [slice_direction(model, slice_name, 2 * math.pi * i / rays) for i in range(count)]
    warm_cpu, all_cpu = [], []
    t0, c0 = time.perf_counter(), time.process_time()
    for i, res in enumerate(iter_kernel_rays(model, dirs, **kw)):
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        start = res.options["start"]
        all_cpu.append(cpu)
        if start != "rest":
            warm_cpu.append(cpu)
        lines.append(
            f"  ray {i:2d} at {360 * i / rays:5.1f} deg: s = {res.scale:.4f}, "
            f"{wall:5.2f} s wall, {cpu:5.2f} s CPU ({start}), {res.iterations} iterations, "
            f"{res.status}"
        )
        t0, c0 = time.perf_counter(), time.process_time()
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    lines.append(f"  load average {load}")
    if warm_cpu:
        lines.append(
            f"  warm-started rays: {len(warm_cpu)} of {count}, CPU median "
            f"{np.median(warm_cpu):.2f} s, max {max(warm_cpu):.2f} s; every ray: max "
            f"{max(all_cpu):.2f} s"
        )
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
