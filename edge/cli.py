"""`coneracer`: one command line for the car, the HIL and the trainer.

Subcommands are contributed by each package through the `coneracer.commands` entry-point group
(see pyproject.toml), so this module, which lives on the car, never imports `hil` or `training`.
Each registrar receives the subparsers object and adds its command with `set_defaults(func=...)`.
A `ConeracerError` (bad input) prints one line naming the problem and exits 2; a `HarnessError` (the
test harness failed, e.g. a lock-step peer that never answered) one line and exit 3; no traceback.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points

from edge.errors import ConeracerError, HarnessError

GROUP = "coneracer.commands"


class Parser(argparse.ArgumentParser):
    """argparse, with a bad flag reported in one line (prog: error: ...) and exit 2, no usage dump."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def int_flag(text: str) -> int:
    """A whole-number flag (its range is checked where the value is used, naming the flag)."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"want a whole number, got {text!r}") from None


def count(lo: int, hi: int):
    """An argparse type: a whole number in lo..hi."""
    def parse(text: str) -> int:
        v = int_flag(text)
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{v} is outside {lo}..{hi}")
        return v
    return parse


def seconds(lo: float, hi: float):
    """An argparse type: a finite number of seconds in lo..hi."""
    import math

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"want a number of seconds, got {text!r}") from None
        if not math.isfinite(v) or not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{text} is outside {lo:g}..{hi:g} s")
        return v
    return parse


def build_parser(registrars=None) -> argparse.ArgumentParser:
    parser = Parser(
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
    except HarnessError as e:
        print(f"{parser.prog} {args.command}: harness error: {e}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print(f"{parser.prog} {args.command}: interrupted", file=sys.stderr)
        return 130


def main(argv=None) -> int:
    return run(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
