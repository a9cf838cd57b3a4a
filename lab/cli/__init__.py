"""The ``balance-lab`` command (also ``python -m lab``).

    balance-lab run [STUDY ...]          the declared studies (default: every paper-*)
    balance-lab list [--studies DIR]     studies (shipped and in DIR) and controllers
    balance-lab new-study NAME           a commented study template, NAME.toml
    balance-lab max-impulse CONTROLLER   one controller's largest survivable impulse
    balance-lab bench                    benchmarks

One module per command group, each exposing ``add_cli(subparsers)``: the core groups
in :data:`CORE_COMMANDS`, the others in :data:`CLI_MODULES`; adding a subcommand is
adding one line there.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from lab.cli import bench, studies

CORE_COMMANDS = (studies, bench)  # balance-lab run, list, max-impulse; balance-lab bench

# Modules that add their own subcommands through ``add_cli(subparsers)``.  One that
# fails to import (a missing optional dependency, a bug) is skipped with a warning, so
# that it cannot take the other subcommands down with it.
CLI_MODULES: tuple[str, ...] = (
    "lab.cli.bound",  # balance-lab bound
    "lab.cli.kernel",  # balance-lab kernel
    "lab.cli.human",  # balance-lab compare-human
    "lab.cli.animate",  # balance-lab animate
    "lab.cli.results",  # balance-lab compare-results
    "lab.cli.mjcf",  # balance-lab mjcf
)


def add_extension_commands(sub, modules=CLI_MODULES) -> list[str]:
    """Let each module in ``modules`` add its subcommands; return those that did."""
    added = []
    for name in modules:
        try:
            mod = importlib.import_module(name)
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

    for mod in CORE_COMMANDS:
        mod.add_cli(sub)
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
