"""`sightlink-gs`: the operator's command line.

Each command lives in its own module with `register(subparsers)`; the module's handler
receives the parsed arguments and returns an exit status. Errors a user can correct are
raised as `SightlinkError` anywhere below and become one line on stderr and exit 2.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from planning.errors import SightlinkError

DESCRIPTION = "sightlink ground station: visibility, relay maps, line-of-sight networks, paths and the fleet."

#: command modules, in the order `--help` lists them
COMMANDS = [
    "groundstation.cmd_visibility",
    "groundstation.cmd_relay",
    "groundstation.cmd_fleet",
    "groundstation.serve",
    "groundstation.cmd_network",
    "groundstation.cmd_plan_path",
    "groundstation.cmd_safety",
]


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors as one line and exit 2, like SightlinkError."""

    def error(self, message: str) -> None:  # pragma: no cover - argparse calls it
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser(prog: str = "sightlink-gs", description: str | None = None,
                 modules: list[str] | None = None) -> argparse.ArgumentParser:
    """A parser with one subcommand per module; each module's `register(sub)` adds its own."""
    parser = _Parser(prog=prog, description=description or DESCRIPTION)
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in COMMANDS if modules is None else modules:
        importlib.import_module(name).register(sub)
    return parser


def run(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> int:
    """Parse, set up logging, run the chosen handler; a SightlinkError becomes one line, exit 2."""
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.handler(args) or 0)
    except SightlinkError as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. piped into `head`
        return 0
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130


def main(argv: list[str] | None = None) -> int:
    return run(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
