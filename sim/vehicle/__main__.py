"""`python -m sim.vehicle ...`: the same as `sightlink-sim vehicle ...`."""

import sys

from sim.cli import main

sys.exit(main(["vehicle", *sys.argv[1:]]))
