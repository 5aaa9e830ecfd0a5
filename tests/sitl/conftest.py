"""Fixtures for the SITL tests: the same test on the simulator and on real ArduPilot.

`backend` is "sim" or "ardupilot"; the ArduPilot case is skipped, with the reason shown,
unless ARDUPILOT_SITL_BIN and ARDUPILOT_SITL_DEFAULTS are set. `vehicles` starts vehicles
(tests/sitl/backends.py) and stops every one at the end of the test; `vehicle` is one at
the default home, and `ready_vehicle` one that has its position estimate (it would arm).
"""

from __future__ import annotations

import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))

from backends import (BACKENDS, SPEEDUP, VehicleHandle, ardupilot_skip_reason,  # noqa: E402
                      start_vehicle, wait_ready_to_arm)


@pytest.fixture(params=BACKENDS)
def backend(request) -> str:
    if request.param == "ardupilot":
        reason = ardupilot_skip_reason()
        if reason is not None:
            pytest.skip(reason)
    return request.param


@pytest.fixture
def vehicles(backend):
    """`vehicles(**options)` starts a vehicle of the test's backend (see `start_vehicle`)."""
    started: list[VehicleHandle] = []

    def start(**options) -> VehicleHandle:
        options.setdefault("speedup", SPEEDUP[backend])
        handle = start_vehicle(backend, **options)
        started.append(handle)
        return handle

    yield start
    for handle in started:
        handle.stop()


@pytest.fixture
def vehicle(vehicles) -> VehicleHandle:
    return vehicles()


@pytest.fixture
def ready_vehicle(vehicle) -> VehicleHandle:
    """A vehicle whose position estimate is good enough to arm (waited for on its messages)."""
    wait_ready_to_arm(vehicle.observer_address, timeout=180)
    return vehicle
