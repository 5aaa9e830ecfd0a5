"""`sightlink-gs`: the operator's command line.

Each command lives in its own module with `register(subparsers)`; the module's handler
receives the parsed arguments and returns an exit status. Errors a user can correct are
raised as `SightlinkError` anywhere below and become one line on stderr and exit 2
(`groundstation.args.explain` words planning's structured errors in this CLI's flags).

Start-up is kept short: the table below names every command, its module and its one-line
help, so `--help` imports no command module at all, and a command imports only its own
module (which imports its heavy dependencies when it runs). Ctrl-C ends any command with
exit status 130.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Callable

from planning.errors import SightlinkError

DESCRIPTION = "sightlink ground station: visibility, relay maps, line-of-sight networks, paths and the fleet."

#: command -> (module, one-line help), in the order `--help` lists them
COMMANDS: dict[str, tuple[str, str]] = {
    "visibility": ("groundstation.cmd_visibility", "exact visibility polygon of a point"),
    "relay-map": ("groundstation.cmd_relay", "build and save a communication map (Algorithm 1)"),
    "relay-chain": ("groundstation.cmd_relay", "optimal relay chain from the operator to a unit"),
    "relay-tree": ("groundstation.cmd_relay", "optimal relay tree from the operator to several units"),
    "fleet": ("groundstation.cmd_fleet", "fleet status and signed go-to orders (Zenoh)"),
    "serve": ("groundstation.serve", "ground-station service: fleet status, placements when the fleet asks"),
    "check": ("groundstation.cmd_network", "is the line-of-sight network valid? (Algorithm 3)"),
    "recover": ("groundstation.cmd_network", "single-vehicle moves that reconnect strayed units (Algorithm 5)"),
    "place": ("groundstation.cmd_network", "regions for N vehicles serving the units, and a patrol (Algorithm 6)"),
    "plan-path": ("groundstation.cmd_plan_path",
                  "RRT* / multi-objective RRT* path for a Dubins, Reeds-Shepp or point vehicle"),
    "safety": ("groundstation.cmd_safety", "construction plans simulated and scored for struck-by risk (ch. 4)"),
}


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors as one line and exit 2, like SightlinkError."""

    def error(self, message: str) -> None:  # pragma: no cover - argparse calls it
        self.exit(2, f"{self.prog}: error: {_one_line(message)}\n")


def _chosen(argv: list[str], commands: dict[str, tuple[str, str]]) -> str | None:
    """The command named in `argv`: its first word that is not a global option."""
    for word in argv:
        if word in commands:
            return word
        if not word.startswith("-"):
            return None
    return None


def build_parser(prog: str = "sightlink-gs", description: str | None = None,
                 commands: dict[str, tuple[str, str]] | None = None,
                 argv: list[str] | None = None) -> argparse.ArgumentParser:
    """A parser with one subcommand per command.

    Only the module of the command that `argv` names is imported and registers its full
    parser (`register(sub)`); the other commands are listed with their help line alone. With
    `argv` None every module is imported (a complete parser, for documentation and tests).
    """
    commands = COMMANDS if commands is None else commands
    parser = _Parser(prog=prog, description=description or DESCRIPTION)
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="COMMAND")
    if argv is None:
        wanted = {module for module, _ in commands.values()}
    else:
        name = _chosen(argv, commands)
        wanted = {commands[name][0]} if name else set()
    registered: set[str] = set()
    for name, (module, summary) in commands.items():
        if module in wanted:
            if module not in registered:
                importlib.import_module(module).register(sub)
                registered.add(module)
        else:
            sub.add_parser(name, help=summary, add_help=False)
    return parser


def run(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> int:
    """Parse, set up logging, run the chosen handler; a SightlinkError becomes one line, exit 2."""
    args = parser.parse_args(argv)
    import logging  # after parsing: `--help` and usage errors need none of it

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    handler = getattr(args, "handler", None)
    if handler is None:  # pragma: no cover - a listed command whose module did not register
        parser.error(f"command {args.command} is not available")
    try:
        return int(handler(args) or 0)
    except SightlinkError as exc:
        from groundstation.args import explain

        print(f"{parser.prog}: error: {_one_line(explain(exc))}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. piped into `head`
        return 0
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130


def _one_line(text: str, limit: int = 400) -> str:
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[: limit - 1] + "…"


def exit_now(code: int) -> None:
    """End the process with `code` at once: after Ctrl-C no thread, at-exit hook or pending
    flush of a half-finished command may hold it up."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


def guarded(prog: str, command: Callable[[], int]) -> int:
    """Run `command`; a module of an extra this installation lacks is one line and exit 2."""
    try:
        return command()
    except ModuleNotFoundError as exc:
        from planning.extras import missing_message

        message = missing_message(exc)
        if message is None:
            raise
        print(f"{prog}: error: {message}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    """Run `sightlink-gs` with `argv` (default: the process's arguments)."""
    words = sys.argv[1:] if argv is None else list(argv)
    code = guarded("sightlink-gs", lambda: run(build_parser(argv=words), words))
    if argv is None and code == 130:
        exit_now(code)
    return code


if __name__ == "__main__":
    sys.exit(main())
