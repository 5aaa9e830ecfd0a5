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
from planning.loaders import load_world
from rover.config import load_config, parse_config
from rover.daemon import Notifier, check_path
import unitfiles

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "systemd" / "rover.example.toml"
UNIT = REPO / "systemd" / "sightlink-rover.service"


def minimal(_changes: dict | None = None, **changes) -> dict:
    doc = {"vehicle_id": 3, "fleet": "f", "world": "field", "security": {"key_hex": "ab" * 16},
           "autopilot": {"address": "tcp:127.0.0.1:5760"}, "zenoh": {"listen": ["tcp/127.0.0.1:7447"]}}
    for key, value in {**(_changes or {}), **changes}.items():
        section, _, name = key.rpartition(".")
        (doc.setdefault(section, {}) if section else doc)[name] = value
    return doc


def write_keys(where: Path, mode: int = 0o600) -> None:
    """The identity files the example names (rover 1 of a roster with rovers 1..4, unit 101)."""
    from comms.auth import Role, issue
    issue("demo", {**{v: Role.ROVER for v in (1, 2, 3, 4)}, 101: Role.UNIT}, where / "issued")
    for src, dst in (("rover-1.key", "rover.key"), ("roster.json", "roster.json"), ("authority.pub", "authority.pub")):
        (where / dst).write_bytes((where / "issued" / src).read_bytes())
    (where / "rover.key").chmod(mode)


def test_example_configuration_loads(tmp_path, monkeypatch):
    write_keys(tmp_path)
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(tmp_path))
    config = load_config(EXAMPLE)
    assert config.vehicle_id == 1 and config.fleet == "demo"
    assert config.credentials.member_id == 1 and not config.credentials.bench
    assert not config.master_key_on_board
    assert config.zenoh.listen and config.autopilot.address == "/dev/sightlink/autopilot"
    assert config.roster.vehicles == (1, 2, 3, 4) and config.recovery.enabled and config.xbee is None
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
    ({"security.identity_file": "x.key"}, "security: set identity_file, roster_file and authority_file, or (bench"),
    ({"security.fleet_key_file": "o.key"}, "security.fleet_key_file: unknown key"),
    ({"orders.clearance_m": -1}, "orders.clearance_m: must be >= 0"),
    ({"orders.deadline_factor": 0.5}, "orders.deadline_factor: must be >= 1"),
    ({"zenoh.tls_ca_file": "ca.pem"}, "tls_ca_file, tls_cert_file and tls_key_file go together"),
    ({"autopilot.source_system": 256}, "autopilot.source_system: at most 255"),
    # a start that may outlast its timeout: the refusal would race the start (#2)
    ({"autopilot.arm_retry_s": 30.0, "orders.start_timeout_s": 10.0}, "orders.start_timeout_s: must exceed"),
    # the live network's tables
    ({"roster.vehicles": [1, 2]}, "roster.vehicles: must hold this rover's own vehicle_id 3"),
    ({"roster.vehicles": [3, 3]}, "roster.vehicles: ids must be unique"),
    ({"roster.vehicles": [3], "roster.units": [3]}, "roster.units: an id cannot be a vehicle and a unit"),
    ({"roster.vehicles": [3], "roster.units": [0]}, "roster.units: expected a list of ids"),
    ({"roster.vehicles": [3], "roster.units": ["a"]}, "roster.units: expected a list of ids"),
    ({"roster.members": [3]}, "roster.members: unknown key"),
    ({"sensing.range_m": 0}, "sensing.range_m: must be > 0"),
    ({"sensing.camera_fps": float("inf")}, "sensing.camera_fps: must be > 0"),
    ({"validity.budget_ms": 70000}, "validity.budget_ms: at most 65535"),
    ({"recovery.vehicle": "tank"}, "recovery.vehicle: must be 'dubins' or 'reeds_shepp'"),
    ({"recovery.path": "rrt"}, "recovery.path: must be 'shortest' or 'car'"),
    ({"recovery.plan_time_s": 2.0, "recovery.bid_ms": 1500}, "recovery.plan_time_s: a bid must be planned within"),
    ({"recovery.enabled": "yes"}, "recovery.enabled: expected bool"),
    ({"xbee.baud": 115200}, "xbee.port: missing (required)"),
    ({"xbee.port": "/dev/ttyUSB0", "xbee.speed": 1}, "xbee.speed: unknown key"),
    ({"radio.port": "x"}, "[radio]: unknown section"),
])
def test_bad_configuration_names_the_key(change, message):
    with pytest.raises(SightlinkError, match=re.escape(message)):
        parse_config(minimal(change), source="rover.toml")


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o660])
def test_key_files_readable_by_others_are_refused(tmp_path, mode):
    write_keys(tmp_path)
    (tmp_path / "rover.key").chmod(mode)
    doc = minimal({"vehicle_id": 1, "fleet": "demo"})
    doc["security"] = {"identity_file": "rover.key", "roster_file": "roster.json", "authority_file": "authority.pub"}
    with pytest.raises(SightlinkError, match=r"security: identity file .*mode 0\d+ lets group or others"):
        parse_config(doc, source="rover.toml", base=tmp_path)
    (tmp_path / "rover.key").chmod(0o600)
    config = parse_config(doc, source="rover.toml", base=tmp_path)
    assert config.credentials.member_id == 1
    # the identity of another member, or a roster of another fleet, is refused
    doc["vehicle_id"] = 2
    with pytest.raises(SightlinkError, match="not the key the roster lists for member 2"):
        parse_config(doc, source="rover.toml", base=tmp_path)
    doc.update(vehicle_id=1, fleet="other")
    with pytest.raises(SightlinkError, match="for fleet 'demo', not 'other'"):
        parse_config(doc, source="rover.toml", base=tmp_path)


def test_a_radio_rover_may_leave_zenoh_out_and_a_roster_turns_the_live_network_on():
    doc = minimal()
    del doc["zenoh"]
    doc["xbee"] = {"port": "/dev/ttyUSB0", "baud": 57600}
    config = parse_config(doc)
    assert config.zenoh is None and config.xbee.port == "/dev/ttyUSB0" and config.roster is None
    both = parse_config(minimal({"xbee.port": "/dev/ttyUSB0", "roster.vehicles": [3, 4], "roster.units": [9]}))
    assert both.zenoh is not None and both.xbee is not None
    assert both.roster.vehicles == (3, 4) and both.roster.units == (9,)
    assert both.sensing.range_m is None and both.validity.period_s == 2.0


def test_bench_master_key_derives_this_vehicles_keys():
    from comms.auth import bench_private_key, fleet_key, public_bytes
    config = parse_config(minimal())
    master = bytes.fromhex("ab" * 16)
    assert config.master_key_on_board and config.credentials.bench
    assert public_bytes(config.credentials.key) == public_bytes(bench_private_key(fleet_key(master), 3))
    assert public_bytes(config.credentials.key) != public_bytes(bench_private_key(fleet_key(master), 4))


def test_missing_required_key_and_bad_toml(tmp_path):
    doc = minimal()
    del doc["world"]
    with pytest.raises(SightlinkError, match="world: missing"):
        parse_config(doc)
    bad = tmp_path / "rover.toml"
    bad.write_text("vehicle_id = \n")
    with pytest.raises(SightlinkError, match="not valid TOML"):
        load_config(bad)
    (tmp_path / "fifo.toml").unlink(missing_ok=True)
    os.mkfifo(tmp_path / "fifo.toml")
    with pytest.raises(SightlinkError, match="not a regular file"):
        load_config(tmp_path / "fifo.toml")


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


@pytest.mark.skipif(not unitfiles.HAVE_ANALYZE, reason="systemd-analyze not installed")
def test_systemd_unit_verifies_cleanly(tmp_path):
    unit = unitfiles.for_this_machine(UNIT, tmp_path)
    assert unitfiles.verify_errors(unit) == ""
    d = unitfiles.directives(UNIT)
    for key, value in [("Type", "notify"), ("Restart", "on-failure"), ("DynamicUser", "yes"),
                       ("ProtectSystem", "strict"), ("ProtectHome", "yes"), ("PrivateTmp", "yes"),
                       ("NoNewPrivileges", "yes"), ("DevicePolicy", "closed"), ("DeviceAllow", "/dev/serial0 rw"),
                       ("DeviceAllow", "/dev/video0 rw"), ("StateDirectory", "sightlink-rover"),
                       ("LoadCredential", "rover.key:/etc/sightlink/rover.key"),
                       ("SystemCallErrorNumber", "EPERM")]:
        assert value in d.get(key, []), (key, value)
    assert "--config /etc/sightlink/rover.toml" in d["ExecStart"][0]


@pytest.mark.skipif(not unitfiles.HAVE_ANALYZE, reason="systemd-analyze not installed")
def test_systemd_unit_exposure_is_low(tmp_path):
    # systemd calls < 4 "OK"; the default for a bare service is 9.6
    assert unitfiles.exposure(unitfiles.for_this_machine(UNIT, tmp_path)) <= 2.0


@pytest.mark.skipif(not unitfiles.HAVE_ANALYZE, reason="systemd-analyze not installed")
def test_numpy_imports_under_the_units_system_call_filter():
    # (#7) without SystemCallErrorNumber= the filter kills the process (SIGSYS) when OpenBLAS
    # calls mbind during `import numpy`; the daemon's own start under the filter is in
    # tests/sitl/test_rover_daemon.py
    pytest.importorskip("pyseccomp")
    proc = unitfiles.popen_under_filter(UNIT, [sys.executable, "-c", "import numpy, zenoh; print('ok')"],
                                        stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0 and out == b"ok\n", (proc.returncode, err[-500:])


# ------------------------------------------------------------------ CLI errors


def run(*cmd: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *cmd], capture_output=True, text=True, timeout=60)


@pytest.mark.slow
def test_rover_cli_bad_config_is_one_line_and_exit_2(tmp_path):
    out = run("rover.daemon", "--config", str(tmp_path / "missing.toml"))
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "no such file" in out.stderr
    cfg = tmp_path / "rover.toml"
    cfg.write_text(EXAMPLE.read_text().replace("$CREDENTIALS_DIRECTORY/", ""))
    out = run("rover.daemon", "--config", str(cfg), "--check", "--offline")
    assert out.returncode == 2 and "rover.key" in out.stderr and "Traceback" not in out.stderr
    # (defect: keys readable by others were only warned about) a key file others can read: exit 2
    write_keys(tmp_path, mode=0o644)
    out = run("rover.daemon", "--config", str(cfg), "--check", "--offline")
    assert out.returncode == 2 and "lets group or others" in out.stderr and out.stderr.count("\n") == 1


def test_rover_cli_check_accepts_a_good_config(tmp_path):
    write_keys(tmp_path)
    doc = tomllib.loads(EXAMPLE.read_text())
    cfg = tmp_path / "rover.toml"
    cfg.write_text(EXAMPLE.read_text().replace("$CREDENTIALS_DIRECTORY/", "")
                   .replace(f'world = "{doc["world"]}"', 'world = "urban"'))
    out = run("rover.daemon", "--config", str(cfg), "--check", "--offline")
    assert out.returncode == 0, out.stderr
    assert "world urban: ok" in out.stdout


def test_rover_cli_detect_dispatch_fails_cleanly_or_runs():
    out = run("rover.daemon", "detect", "--help")
    assert "Traceback" not in out.stderr
    assert out.returncode == 0 or (out.returncode == 2 and out.stderr.count("\n") == 1)


@pytest.mark.parametrize("args, message", [
    (["goto", "1", "3,4", "--fleet", "f", "--connect", "tcp/127.0.0.1:1"], "no identity"),
    (["goto", "1", "nan,4", "--fleet", "f"], "finite"),
    (["status", "--once", "--fleet", "f", "--key-file", "/nonexistent/k"], "fleet master key file /nonexistent/k: no such file"),
    (["status", "--once", "--key-file", "/nonexistent/k"], "no fleet name"),
])
def test_fleet_cli_bad_input_is_one_line_and_exit_2(args, message, monkeypatch):
    monkeypatch.delenv("SIGHTLINK_FLEET_KEY", raising=False)
    out = run("groundstation.cli", "fleet", *args)
    assert out.returncode == 2, out.stderr
    assert message in out.stderr and out.stderr.count("\n") == 1


@pytest.mark.slow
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
    assert config.credentials.bench and config.credentials.member_id == 4


def test_fleet_keys_issues_identities_a_rover_loads(tmp_path):
    out_dir = tmp_path / "keys" / "new"  # --out is created
    out = run("groundstation.cli", "fleet", "keys", "--fleet", "f", "--rovers", "5,6", "--units", "101",
              "--out", str(out_dir))
    assert out.returncode == 0, out.stderr
    names = {p.name for p in out_dir.iterdir()}
    assert names == {"authority.key", "authority.pub", "roster.json", "rover-5.key", "rover-6.key", "unit-101.key",
                     "gs-65280.key"}
    assert all((out_dir / n).stat().st_mode & 0o777 == 0o600 for n in names if n.endswith(".key"))
    # never over existing files
    again = run("groundstation.cli", "fleet", "keys", "--fleet", "f", "--rovers", "5", "--out", str(out_dir))
    assert again.returncode == 2 and "exists" in again.stderr and again.stderr.count("\n") == 1
    # a rover configured with its files loads; with another rover's identity it does not
    doc = minimal({"vehicle_id": 5})
    doc["security"] = {"identity_file": "keys/new/rover-5.key", "roster_file": "keys/new/roster.json",
                       "authority_file": "keys/new/authority.pub"}
    config = parse_config(doc, base=tmp_path)
    assert config.credentials.member_id == 5 and not config.master_key_on_board
    # revocation: a new roster without rover 6, same authority, rover 5 keeps its key
    revoked = run("groundstation.cli", "fleet", "keys", "--fleet", "f", "--rovers", "5", "--units", "101",
                  "--from", str(out_dir / "roster.json"), "--authority-file", str(out_dir / "authority.key"),
                  "--out", str(tmp_path / "v2"))
    assert revoked.returncode == 0 and "revoked [6]" in revoked.stdout, revoked.stderr
    doc["security"]["roster_file"] = "v2/roster.json"
    assert parse_config(doc, base=tmp_path).credentials.roster.version == 2
    doc["vehicle_id"] = 6
    doc["security"]["identity_file"] = "keys/new/rover-6.key"
    with pytest.raises(SightlinkError, match="member 6 is not in it"):
        parse_config(doc, base=tmp_path)
