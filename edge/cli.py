"""`coneracer`: one command line for the car, the HIL and the trainer.

Subcommands are contributed by each package through the `coneracer.commands` entry-point group
(see pyproject.toml), so this module, which lives on the car, never imports `hil` or `training`.
Each registrar receives the subparsers object and adds its command with `set_defaults(func=...)`.
A `ConeracerError` (bad input) prints one line naming the problem and exits 2; no traceback.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points

from edge.errors import ConeracerError

GROUP = "coneracer.commands"


def build_parser(registrars=None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="coneracer",
        description="Autonomous Formula Student runtime, HIL simulator and trainer.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    if registrars is None:
        registrars = [ep.load() for ep in sorted(entry_points(group=GROUP), key=lambda e: e.name)]
    for register in registrars:
        register(sub)
    return parser


def run(parser: argparse.ArgumentParser, argv=None) -> int:
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConeracerError as e:
        print(f"{parser.prog} {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{parser.prog} {args.command}: interrupted", file=sys.stderr)
        return 130


def main(argv=None) -> int:
    return run(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
