"""rover.config, the path check, sd_notify, the systemd unit, and CLI errors of rover and fleet."""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import shapely
from hypothesis import given, settings, strategies as st

from comms.messages import RefusalReason
from planning.errors import SightlinkError
from planning.world import load_world
from rover.config import load_config, parse_config
from rover.daemon import Notifier, check_path

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "systemd" / "rover.example.toml"
UNIT = REPO / "systemd" / "sightlink-rover.service"


def minimal(**changes) -> dict:
    doc = {"vehicle_id": 3, "fleet": "f", "world": "field", "security": {"key_hex": "ab" * 16},
           "autopilot": {"address": "tcp:127.0.0.1:5760"}, "zenoh": {"listen": ["tcp/127.0.0.1:7447"]}}
    for key, value in changes.items():
        section, _, name = key.rpartition(".")
        (doc.setdefault(section, {}) if section else doc)[name] = value
    return doc


def test_example_configuration_loads(tmp_path, monkeypatch):
    (tmp_path / "fleet.key").write_text(os.urandom(32).hex())
    (tmp_path / "fleet.key").chmod(0o600)
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(tmp_path))
    config = load_config(EXAMPLE)
    assert config.vehicle_id == 1 and config.fleet == "demo"
    assert config.zenoh.listen and config.autopilot.address == "/dev/serial0"
    # every key of the example is documented by a comment just above it
    lines = EXAMPLE.read_text().splitlines()
    for i, line in enumerate(lines):
        if re.match(r"^[a-z_]+ = ", line):
            assert lines[i - 1].startswith("#"), f"undocumented key: {line}"


@pytest.mark.parametrize("change, message", [
    ({"vehicle_idd": 1}, "vehicle_idd: unknown key"),
    ({"autopilot.baudrate": 1}, "autopilot.baudrate: unknown key"),
    ({"vehicle_id": "3"}, "vehicle_id: expected int"),
    ({"vehicle_id": 0xFF00}, "vehicle_id: must be in"),
    ({"fleet": "a b"}, "fleet: fleet name"),
    ({"state_rate_hz": 0}, "state_rate_hz: must be > 0"),
    ({"state_rate_hz": float("nan")}, "state_rate_hz: must be > 0"),
    ({"zenoh.listen": ["0.0.0.0"]}, "zenoh: not a zenoh endpoint"),
    ({"autopilot.address": "com3"}, "autopilot.address: autopilot address must be"),
    ({"orders.method": "teleport"}, "orders.method: must be 'guided' or 'mission'"),
    ({"orders.hold_on_arrival": 1}, "orders.hold_on_arrival: expected bool"),
    ({"security.key_hex": "abcd"}, "at least 16 bytes"),
    ({"security.key_file": "x.key"}, "exactly one of key_file and key_hex"),
])
def test_bad_configuration_names_the_key(change, message):
    with pytest.raises(SightlinkError, match=re.escape(message)):
        parse_config(minimal(**change), source="rover.toml")


def test_missing_required_key_and_bad_toml(tmp_path):
    doc = minimal()
    del doc["world"]
    with pytest.raises(SightlinkError, match="world: missing"):
        parse_config(doc)
    bad = tmp_path / "rover.toml"
    bad.write_text("vehicle_id = \n")
    with pytest.raises(SightlinkError, match="not valid TOML"):
        load_config(bad)


# ------------------------------------------------------------------ the path check


def reference_verdict(world, start, waypoints):
    """The same rules through shapely alone: closed free space must cover every point and leg."""
    free = world.free_space
    for k, p in enumerate(waypoints):
        if not free.covers(shapely.Point(p)):
            inside_obstacle = any(o.contains(shapely.Point(p)) for o in world.obstacles)
            return (RefusalReason.WAYPOINT_IN_OBSTACLE if inside_obstacle else RefusalReason.OUTSIDE_BOUNDARY), k
    prev = start
    for k, p in enumerate(waypoints):
        if not free.covers(shapely.LineString([prev, p])):
            return RefusalReason.LEG_BLOCKED, k
        prev = p
    return None


@pytest.mark.parametrize("name", ["field", "urban"])
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_check_path_agrees_with_shapely(name, data):
    world = load_world(name)
    x0, y0, x1, y1 = world.bounds
    # a quarter-metre-offset grid keeps points off the integer-vertex edges by far more than
    # the kernel's tolerance, where "on the edge" would depend on the tolerance chosen
    coord = st.tuples(st.integers(2 * int(x0) - 20, 2 * int(x1) + 20).map(lambda i: i * 0.5 + 0.25),
                      st.integers(2 * int(y0) - 20, 2 * int(y1) + 20).map(lambda i: i * 0.5 + 0.25))
    start = (10.0, 10.0) if name == "field" else (5.0, 5.0)
    waypoints = data.draw(st.lists(coord, min_size=1, max_size=4))
    assert check_path(world, start, waypoints) == reference_verdict(world, start, waypoints)


def test_check_path_cases():
    world = load_world("field")  # obstacle spans (36..70, 30..68)
    assert check_path(world, (10, 10), [(20, 80), (80, 80), (80, 20)]) is None
    assert check_path(world, (10, 10), [(50, 50)]) == (RefusalReason.WAYPOINT_IN_OBSTACLE, 0)
    assert check_path(world, (10, 10), [(20, 20), (150, 20)]) == (RefusalReason.OUTSIDE_BOUNDARY, 1)
    assert check_path(world, (10, 10), [(20, 80), (80, 20)]) == (RefusalReason.LEG_BLOCKED, 1)
    assert check_path(world, (10, 10), [(float("nan"), 1)]) == (RefusalReason.BAD_WAYPOINT, 0)
    # running along the obstacle's edge is allowed (closed free space)
    assert check_path(world, (36, 10), [(36, 90)]) is None


# ------------------------------------------------------------------ sd_notify


def test_notifier_speaks_the_datagram_protocol_and_never_blocks(tmp_path):
    path = str(tmp_path / "n.sock")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as rx:
        rx.bind(path)
        n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "4000000"})
        assert n.watchdog_interval == 2.0
        assert n.notify("READY=1", "STATUS=ok")
        assert rx.recv(100) == b"READY=1\nSTATUS=ok"
        # nobody reads: the queue fills and sends fail instead of blocking the daemon
        results = [n.notify("WATCHDOG=1") for _ in range(2000)]
        assert not all(results)
        n.close()
    name = f"sightlink-test-{os.getpid()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as rx:
        rx.bind("\0" + name)
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.notify("READY=1") and rx.recv(100) == b"READY=1"
        n.close()
    assert not Notifier({}).notify("READY=1")
    assert Notifier({"WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1"}).watchdog_interval is None


# ------------------------------------------------------------------ systemd unit


def _unit_for_this_machine(tmp_path) -> Path:
    # ExecStart must name an existing executable for verify; point it at this install's script
    exe = shutil.which("sightlink-rover") or str(Path(sys.executable).parent / "sightlink-rover")
    unit = tmp_path / "sightlink-rover.service"
    unit.write_text(UNIT.read_text().replace("/usr/local/bin/sightlink-rover", exe))
    return unit


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_unit_verifies_cleanly(tmp_path):
    unit = _unit_for_this_machine(tmp_path)
    out = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stderr == "", out.stderr
    text = UNIT.read_text()
    for directive in ["Type=notify", "WatchdogSec=", "Restart=on-failure", "DynamicUser=yes",
                      "ProtectSystem=strict", "ProtectHome=yes", "PrivateTmp=yes", "NoNewPrivileges=yes",
                      "DevicePolicy=closed", "DeviceAllow=/dev/serial0 rw", "DeviceAllow=/dev/video0 rw",
                      "--config /etc/sightlink/rover.toml"]:
        assert directive in text


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_unit_exposure_is_low(tmp_path):
    unit = _unit_for_this_machine(tmp_path)
    out = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(unit)],
                         capture_output=True, text=True, timeout=60)
    level = float(re.search(r"Overall exposure level for \S+: ([\d.]+)", out.stdout).group(1))
    assert level <= 3.0  # systemd calls < 4 "OK"; the default for a bare service is 9.6


# ------------------------------------------------------------------ CLI errors


def run(*cmd: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *cmd], capture_output=True, text=True, timeout=60)


def test_rover_cli_bad_config_is_one_line_and_exit_2(tmp_path):
    out = run("rover.daemon", "--config", str(tmp_path / "missing.toml"))
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "cannot read" in out.stderr
    cfg = tmp_path / "rover.toml"
    cfg.write_text(EXAMPLE.read_text().replace("$CREDENTIALS_DIRECTORY/", ""))
    out = run("rover.daemon", "--config", str(cfg), "--check")
    assert out.returncode == 2 and "fleet.key" in out.stderr and "Traceback" not in out.stderr


def test_rover_cli_check_accepts_a_good_config(tmp_path):
    key = tmp_path / "fleet.key"
    key.write_text(os.urandom(32).hex())
    key.chmod(0o600)
    doc = tomllib.loads(EXAMPLE.read_text())
    cfg = tmp_path / "rover.toml"
    cfg.write_text(EXAMPLE.read_text().replace("$CREDENTIALS_DIRECTORY/", "")
                   .replace(f'world = "{doc["world"]}"', 'world = "urban"'))
    out = run("rover.daemon", "--config", str(cfg), "--check")
    assert out.returncode == 0, out.stderr
    assert "world urban: ok" in out.stdout


@pytest.mark.parametrize("args, message", [
    (["goto", "1", "3,4", "--fleet", "f", "--connect", "tcp/127.0.0.1:1"], "no fleet key"),
    (["goto", "1", "nan,4", "--fleet", "f"], "finite"),
    (["status", "--once", "--fleet", "f", "--key-file", "/nonexistent/k"], "cannot read the fleet key"),
    (["status", "--once", "--key-file", "/nonexistent/k"], "no fleet name"),
])
def test_fleet_cli_bad_input_is_one_line_and_exit_2(args, message, monkeypatch):
    monkeypatch.delenv("SIGHTLINK_FLEET_KEY", raising=False)
    out = run("groundstation.cli", "fleet", *args)
    assert out.returncode == 2, out.stderr
    assert message in out.stderr and out.stderr.count("\n") == 1


def test_fleet_goto_without_vehicle_reports_no_reply(tmp_path):
    port = socket.socket()
    port.bind(("127.0.0.1", 0))
    free = port.getsockname()[1]
    port.close()
    key = tmp_path / "k"
    key.write_text("ab" * 32)
    key.chmod(0o600)
    out = run("groundstation.cli", "fleet", "goto", "9", "1,2", "--fleet", "f", "--key-file", str(key),
              "--listen", f"tcp/127.0.0.1:{free}", "--reply-timeout", "0.5", "--json")
    assert out.returncode == 1
    assert '"status": "no_reply"' in out.stdout


def test_config_text_round_trips():
    from rover.config import config_text
    text = config_text(4, "f", "urban", "udpin:127.0.0.1:14550", key_hex="cd" * 16,
                       connect=["tcp/127.0.0.1:7447"], state_rate_hz=4, method="mission", hold_on_arrival=False)
    config = parse_config(tomllib.loads(text))
    assert (config.vehicle_id, config.world, config.state_rate_hz) == (4, "urban", 4.0)
    assert config.zenoh.connect == ("tcp/127.0.0.1:7447",) and config.zenoh.listen == ()
    assert (config.orders.method, config.orders.hold_on_arrival) == ("mission", False)
    assert config.key == bytes.fromhex("cd" * 16)
