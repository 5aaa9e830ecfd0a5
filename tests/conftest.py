"""Shared test set-up: make tests/helpers importable from every test folder; fixtures."""

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="module", params=["numpy", "compiled"])
def kernel(request):
    """Runs a module's tests with each line-of-sight kernel (the compiled one for any size).

    Use with `pytestmark = pytest.mark.usefixtures("kernel")`; the compiled kernel is
    skipped when numba is not installed.
    """
    from planning import losgrid

    if request.param == "compiled" and not losgrid.available():
        pytest.skip("numba is not installed")
    saved = os.environ.get("SIGHTLINK_JIT")
    os.environ["SIGHTLINK_JIT"] = "0" if request.param == "numpy" else "1"
    yield request.param
    if saved is None:
        del os.environ["SIGHTLINK_JIT"]
    else:
        os.environ["SIGHTLINK_JIT"] = saved


#: modules whose tests run daemons, simulators or radios against the clock. The suite runs on
#: two workers (`pytest -n 2 --dist loadgroup`, README): the fleets (many daemons at once) go to
#: one worker, one after another, so no two fleets share the machine; the tests of one daemon or
#: one radio to the other, one after another; the computations fill in beside them
FLEETS = frozenset({"test_mission", "test_mission_outcomes", "test_foxglove", "test_rover_live", "test_examples"})
RIGS = frozenset({
    "test_attacks", "test_comms_zenoh", "test_doctor", "test_fleet_validity", "test_gs_serve",
    "test_gs_serve_dispatch", "test_nmea", "test_qgc_plans", "test_rover_orders", "test_unit_daemon",
    "test_unit_gpsd", "test_validity_service", "test_xbee_emulator", "test_xbee_multi", "test_xbee_transport",
    "test_autopilot", "test_rover_daemon", "test_simulator", "test_demo",
})


def pytest_collection_modifyitems(config, items):
    fleet, rig = pytest.mark.xdist_group("fleet"), pytest.mark.xdist_group("rig")
    for item in items:
        stem = Path(str(item.fspath)).stem
        if stem in FLEETS:
            item.add_marker(fleet)
        elif stem in RIGS:
            item.add_marker(rig)
