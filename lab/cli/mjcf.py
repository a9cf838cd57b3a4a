"""``balance-lab mjcf MODEL [-o FILE] [--welded]``: a model of the lab as MuJoCo's MJCF.

The chain of ``MODEL`` (``fig4``, ``table2``, ``biped`` or ``BUILDER[:k=v,...]``) on the
default foot (:class:`lab.core.contact.Contact`, heel and toe the failure criteria's
``foot_m``), as :func:`lab.core.mjcf.mjcf_xml` writes it: open it with
``python -m mujoco.viewer --mjcf FILE``.  The file's time step is ``--dt`` (default: the
step of :func:`lab.simulate`), so the contact's time constant spans at least two steps
in MuJoCo's own tools too.
"""

from __future__ import annotations

import inspect
import sys
from pathlib import Path

from lab.core.failure import FailureCriteria
from lab.core.mjcf import mjcf_xml
from lab.core.models import model_params, parse_model
from lab.core.params import check_positive
from lab.sim.simulate import simulate

DEFAULT_DT = inspect.signature(simulate).parameters["dt"].default  # [s]


def _cli(args) -> int:
    builder, params = parse_model(args.model)
    chain = model_params(builder, params)
    dt = check_positive("--dt", args.dt)
    xml = mjcf_xml(chain, None, FailureCriteria().foot_m, welded=args.welded, dt=dt)
    if args.output in (None, "-"):
        sys.stdout.write(xml)
        return 0
    out = Path(args.output)
    if out.parent and not out.parent.exists():
        raise ValueError(
            f"-o {args.output!r} is not allowed: the folder {out.parent} does not exist"
        )
    out.write_text(xml)
    print(f"wrote {out}")
    return 0


def add_cli(subparsers) -> None:
    """``balance-lab mjcf MODEL [-o FILE] [--welded]``."""
    p = subparsers.add_parser(
        "mjcf",
        help="write a model's MuJoCo MJCF (the chain on its box foot)",
        description=__doc__,
    )
    p.add_argument("model", help="fig4, table2, biped, or BUILDER[:k=v,...]")
    p.add_argument("-o", "--output", default=None, metavar="FILE", help="file to write [stdout]")
    p.add_argument("--welded", action="store_true", help="the foot fixed to the world")
    p.add_argument("--dt", type=float, default=DEFAULT_DT, help=f"time step [s] [{DEFAULT_DT:g}]")
    p.set_defaults(func=_cli)
