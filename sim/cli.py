"""`sightlink-sim`: the simulators that stand in for hardware.

Each subcommand lives in its own module with `register(subparsers)`; the handler receives
the parsed arguments and returns an exit status. `SightlinkError` becomes one line on
stderr and exit 2.
"""

from __future__ import annotations

import sys

from groundstation.cli import build_parser, run

#: subcommand modules, in the order `--help` lists them
SUBCOMMANDS = [
    "sim.vehicle",
    "sim.demo",
    "sim.radio",
]


def main(argv: list[str] | None = None) -> int:
    return run(build_parser("sightlink-sim", "sightlink simulators that stand in for the hardware.", SUBCOMMANDS), argv)


if __name__ == "__main__":
    sys.exit(main())
