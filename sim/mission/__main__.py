"""`python -m sim.mission [ARGS]` is `sightlink-sim mission [ARGS]`."""

import sys

from sim.cli import main

sys.exit(main(["mission", *sys.argv[1:]]))
