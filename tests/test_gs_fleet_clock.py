"""`sightlink-gs fleet` stamps its frames in the fleet's clock: a simulation's `[clock]` table
(speed-up and origin, as every member of the simulation has it) makes its orders' stamps and
expiries simulated UTC, which the rovers of that simulation accept as fresh."""

from __future__ import annotations

import time

import pytest

from comms.clock import ScaledClock, WallClock
from groundstation.cli import build_parser
from groundstation.cmd_fleet import connection


def args_for(tmp_path, clock: str):
    conf = tmp_path / "gs.toml"
    conf.write_text('fleet = "f"\nkey_hex = "' + "11" * 32 + '"\n' + clock)
    return build_parser().parse_args(["fleet", "status", "--once", "--config", str(conf),
                                      "--connect", "tcp/127.0.0.1:7447"])


def test_the_config_clock_table_sets_the_stamps(tmp_path):
    origin = time.time() - 100.0
    conn = connection(args_for(tmp_path, f"[clock]\nspeedup = 4\norigin_unix = {origin!r}\n"))
    assert isinstance(conn.clock, ScaledClock)
    # n wall seconds after the origin, the simulation is 4n past it
    stamp, wall = conn.clock.stamp_ms() / 1000, time.time()
    assert stamp == pytest.approx(origin + 4 * (wall - origin), abs=0.5)
    assert isinstance(connection(args_for(tmp_path, "")).clock, WallClock)
