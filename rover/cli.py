"""`sightlink-rover`: the front door of the vehicle daemon, light enough for `--help`.

    sightlink-rover --config /etc/sightlink/rover.toml            # run the daemon (rover.daemon)
    sightlink-rover --config /etc/sightlink/rover.toml --check    # configuration + autopilot parameters
    sightlink-rover doctor --config /etc/sightlink/rover.toml     # a field engineer's checks (rover.doctor)
    sightlink-rover detect IMAGE ...                              # camera unit detection (rover.detect)

Parsing imports only argparse: `--help` and usage errors never load the daemon, numpy or the
transports. A subcommand imports its own module, the daemon is imported only to run.
"""

from __future__ import annotations

import argparse
import sys

#: where the rover's configuration lives on a vehicle (README, "Deployment on a Raspberry Pi")
DEFAULT_PATH = "/etc/sightlink/rover.toml"

COMMANDS = """\
commands:
  (none)   run the daemon: --config FILE [-v], or check it: --check [--offline] [--check-timeout S]
  doctor   check what a field engineer would: devices, keys, autopilot, position, camera, clock,
           Zenoh (`sightlink-rover doctor --help`)
  detect   find units in camera frames (`sightlink-rover detect --help`)
"""


def build_parser() -> argparse.ArgumentParser:
    """The daemon's own options (the subcommands have their parsers in their modules)."""
    parser = argparse.ArgumentParser(
        prog="sightlink-rover", epilog=COMMANDS, formatter_class=argparse.RawDescriptionHelpFormatter,
        usage="%(prog)s [--config FILE] [-v] [--check [--offline] [--check-timeout S]]\n"
              "       %(prog)s doctor [--config FILE] ...\n       %(prog)s detect IMAGE ...",
        description="sightlink's vehicle daemon: orders, the live network and local recovery.")
    parser.add_argument("--config", default=DEFAULT_PATH, help=f"rover TOML configuration (default {DEFAULT_PATH})")
    parser.add_argument("-v", "--verbose", action="store_true", help="log details")
    parser.add_argument("--check", action="store_true",
                        help="validate the configuration and the world, read the autopilot's parameters "
                             "and say what is missing, then exit (0 all set, 1 something missing)")
    parser.add_argument("--offline", action="store_true", help="with --check: do not contact the autopilot")
    parser.add_argument("--check-timeout", type=float, default=10.0, metavar="S",
                        help="with --check: wait S s for the autopilot (10)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run `sightlink-rover` with `argv` (default: the process's arguments)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["detect"]:
        try:
            from rover.detect import main as detect_main
        except ImportError as exc:
            print(f"sightlink-rover: error: detection needs OpenCV, which this installation lacks "
                  f"({exc}): pip install 'sightlink[camera]'", file=sys.stderr)
            return 2
        return detect_main(argv[1:])
    if argv[:1] == ["doctor"]:
        from rover.doctor import main as doctor_main

        return doctor_main(argv[1:])
    args = build_parser().parse_args(argv)
    from rover.daemon import run

    return run(args)


if __name__ == "__main__":
    sys.exit(main())
