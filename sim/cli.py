"""`sightlink-sim`: the simulators that stand in for hardware.

Each subcommand lives in its own module with `register(subparsers)`; the handler receives
the parsed arguments and returns an exit status. `SightlinkError` becomes one line on
stderr and exit 2; Ctrl-C exit 130 (as in `sightlink-gs`, whose parser machinery this uses).
"""

from __future__ import annotations

import sys

from groundstation.cli import build_parser, exit_now, guarded, run

DESCRIPTION = "sightlink simulators that stand in for the hardware."

#: subcommand -> (module, one-line help), in the order `--help` lists them
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "mission": ("sim.mission", "the whole fleet as processes: validity and repairs, measured"),
    "campaign": ("sim.mission.campaign", "many missions in parallel: the policies side by side with the bound"),
    "vehicle": ("sim.vehicle", "run a MAVLink 2 rover simulator"),
    "demo": ("sim.demo", "a simulated relay mission, end to end"),
    "radio": ("sim.radio", "emulate N XBee 3 DigiMesh modules on pseudo-terminals"),
}


def main(argv: list[str] | None = None) -> int:
    """Run `sightlink-sim` with `argv` (default: the process's arguments)."""
    words = sys.argv[1:] if argv is None else list(argv)
    code = guarded("sightlink-sim", lambda: run(build_parser("sightlink-sim", DESCRIPTION, SUBCOMMANDS, argv=words),
                                                words))
    if argv is None and code == 130:
        exit_now(code)
    return code


if __name__ == "__main__":
    sys.exit(main())
