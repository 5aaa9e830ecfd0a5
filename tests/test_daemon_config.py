"""The daemons' configuration kit (`comms.daemonconfig`) and the three daemons' command lines
facing files and values that make no sense: each run as a real process, each answered with
one line naming the file or the key and exit status 2, never a hang or a traceback."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from comms import daemonconfig as kit
from comms.auth import generate_key
from planning.errors import SightlinkError

from helpers import ROOT, assert_user_error


def fail(key: str, message: str) -> SightlinkError:
    return SightlinkError(f"t.toml: {key}: {message}")


# ------------------------------------------------------------------ the kit's checks

@pytest.mark.parametrize("value, kw, message", [
    (float("nan"), {}, "must be > 0"), (float("inf"), {}, "must be > 0"), (-1, {}, "must be > 0"),
    (0, {}, "must be > 0"), (-0.5, {"zero": True}, "must be >= 0"), (True, {}, "expected a number"),
    ("3", {}, "expected a number"), (11, {"hi": 10}, "at most 10"), (0.5, {"lo": 1}, "at least 1"),
    (10 ** 400, {"hi": 1e9}, "at most 1e+09"),
])
def test_number_refuses(value, kw, message):
    with pytest.raises(SightlinkError, match=re.escape(f"t.toml: k: {message}")):
        kit.number(value, "k", fail, **kw)


def test_number_rate_interval_port_accept_what_makes_sense():
    assert kit.number(0, "k", fail, zero=True) == 0 and kit.number(7, "k", fail, hi=7) == 7
    assert kit.rate(kit.MIN_RATE_HZ, "r", fail, hi=10) == kit.MIN_RATE_HZ and kit.rate(10, "r", fail, hi=10) == 10.0
    assert kit.interval(kit.MAX_INTERVAL_S, "i", fail) == kit.MAX_INTERVAL_S
    assert kit.interval(0, "i", fail, zero=True) == 0.0
    assert kit.port(1, "p", fail) == 1 and kit.port(65535, "p", fail) == 65535


@pytest.mark.parametrize("check, value, message", [
    (lambda v: kit.rate(v, "r", fail, hi=50), 1e-300, "r: at least 0.01 Hz"),
    (lambda v: kit.rate(v, "r", fail, hi=50), 51, "r: at most 50"),
    (lambda v: kit.rate(v, "r", fail, hi=50), 0, "r: must be > 0"),
    (lambda v: kit.interval(v, "i", fail), 1e308, "i: at most 86400 s"),
    (lambda v: kit.interval(v, "i", fail, hi=60), 61, "i: at most 60 s"),
    (lambda v: kit.port(v, "p", fail), 0, "p: must be a port in 1..65535"),
    (lambda v: kit.port(v, "p", fail), 65536, "p: must be a port"),
    (lambda v: kit.port(v, "p", fail), True, "p: must be a port"),
    (lambda v: kit.endpoints(v, "z", fail), ["tcp/127.0.0.1:99999"], "z: port 99999"),
    (lambda v: kit.endpoints(v, "z", fail), ["127.0.0.1:0"], "z: port 0"),
    (lambda v: kit.endpoints(v, "z", fail), ["tcp/[::1]:70000#iface=lo"], "z: port 70000"),
    (lambda v: kit.endpoints(v, "z", fail), [7447], "z: expected a list of strings"),
])
def test_rates_intervals_ports_out_of_bounds_name_the_key(check, value, message):
    with pytest.raises(SightlinkError, match=re.escape(message)):
        check(value)


def test_endpoints_keep_their_form():
    assert kit.endpoints(["127.0.0.1:7447", "udp/[::1]:1#x=y", "unixsock-stream/tmp/z"], "z", fail) == (
        "tcp/127.0.0.1:7447", "udp/[::1]:1#x=y", "unixsock-stream/tmp/z")


def test_directory_is_a_directory_or_to_be_made_below_one(tmp_path):
    (tmp_path / "d").mkdir()
    (tmp_path / "f").write_text("")
    os.mkfifo(tmp_path / "p")
    (tmp_path / "link").symlink_to(tmp_path / "d")
    assert kit.directory(str(tmp_path / "d"), "s", fail) == str(tmp_path / "d")
    assert kit.directory(str(tmp_path / "link"), "s", fail) == str(tmp_path / "link")
    assert kit.directory(str(tmp_path / "new" / "deeper"), "s", fail) == str(tmp_path / "new" / "deeper")
    for name, kind in (("f", "a regular file"), ("p", "a FIFO"), ("f/below", "a regular file")):
        with pytest.raises(SightlinkError, match=re.escape(f"t.toml: s: {tmp_path / name}") + ".*" + kind):
            kit.directory(str(tmp_path / name), "s", fail)
    with pytest.raises(SightlinkError, match="a device"):
        kit.directory("/dev/null", "s", fail)


# ------------------------------------------------------------------ the daemons as processes

def run(module: str, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=60,
                          cwd=ROOT, env=env)


KEY = "ab" * 32

ROVER = f'''vehicle_id = 3
fleet = "f"
world = "field"
state_rate_hz = 2.0
[security]
key_hex = "{KEY}"
[autopilot]
address = "tcp:127.0.0.1:5760"
[zenoh]
listen = ["tcp/127.0.0.1:7447"]
[validity]
period_s = 2.0
'''

UNIT = f'''unit_id = 101
fleet = "f"
world = "field"
beacon_rate_hz = 1.0
[security]
key_hex = "{KEY}"
[gpsd]
port = 2947
fix_timeout_s = 3.0
[zenoh]
connect = ["tcp/127.0.0.1:7447"]
'''

GS = '''fleet = "f"
world = "field"
[security]
key_file = "fleet.key"
[roster]
vehicles = [1, 2]
units = [101]
[zenoh]
listen = ["tcp/127.0.0.1:7447"]
[limits]
min_interval_s = 30.0
'''

#: each daemon: (module and arguments before the file, its configuration, its --check flags)
DAEMONS = {
    "rover": (("rover.daemon", "--config"), ROVER, ("--check", "--offline")),
    "unit": (("unit.daemon", "--config"), UNIT, ("--check",)),
    "gs": (("groundstation.cli", "serve", "--config"), GS, ("--check",)),
}


def write(tmp: Path, text: str) -> Path:
    key = tmp / "fleet.key"
    if not key.exists():
        fd = os.open(key, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(generate_key().hex())
    cfg = tmp / "daemon.toml"
    cfg.write_bytes(text.encode() if isinstance(text, str) else text)
    return cfg


@pytest.mark.parametrize("daemon", sorted(DAEMONS))
def test_the_good_configuration_checks_clean(tmp_path, daemon):
    (module, *pre), text, check = DAEMONS[daemon]
    out = run(module, *pre, str(write(tmp_path, text)), *check)
    assert out.returncode == 0, out.stderr


@pytest.mark.parametrize("daemon", sorted(DAEMONS))
@pytest.mark.parametrize("what", ["fifo", "device", "bad utf-8"])
def test_a_file_that_is_no_configuration_is_refused_at_once(tmp_path, daemon, what):
    """A FIFO without a writer would block a plain open() for ever; /dev/zero would be read
    until memory runs out; invalid UTF-8 would end in a traceback."""
    (module, *pre), _, _ = DAEMONS[daemon]
    if what == "fifo":
        path = tmp_path / "config.toml"
        os.mkfifo(path)
        needle = "a FIFO"
    elif what == "device":
        path, needle = Path("/dev/zero"), "a device"
    else:
        path = write(tmp_path, b'fleet = "f\xff\xfe"\n')
        needle = "not UTF-8"
    assert_user_error(run(module, *pre, str(path)), str(path), needle)


CASES = {
    # daemon: [(a change of the good text, the key the one line must name), ...]
    "rover": [
        (("listen = [\"tcp/127.0.0.1:7447\"]", "listen = [\"tcp/127.0.0.1:99999\"]"), "zenoh.listen: port 99999"),
        (("address = \"tcp:127.0.0.1:5760\"", "address = \"tcp:127.0.0.1:99999\""), "autopilot.address"),
        (("state_rate_hz = 2.0", "state_rate_hz = 1e-300"), "state_rate_hz: at least"),
        (("period_s = 2.0", "period_s = 1e308"), "validity.period_s: at most"),
    ],
    "unit": [
        (("port = 2947", "port = 99999"), "gpsd.port: must be a port in 1..65535"),
        (("connect = [\"tcp/127.0.0.1:7447\"]", "connect = [\"127.0.0.1:99999\"]"), "zenoh.connect: port 99999"),
        (("beacon_rate_hz = 1.0", "beacon_rate_hz = 1e-300"), "beacon_rate_hz: at least"),
        (("fix_timeout_s = 3.0", "fix_timeout_s = 1e308"), "gpsd.fix_timeout_s: at most"),
        (("[zenoh]", "[xbee]\nport = \"/dev/ttyUSB0\"\ntx_timeout_s = 1e308\n[zenoh]"), "xbee.tx_timeout_s: at most"),
    ],
    "gs": [
        (("listen = [\"tcp/127.0.0.1:7447\"]", "listen = [\"tcp/127.0.0.1:99999\"]"), "zenoh.listen: port 99999"),
        (("min_interval_s = 30.0", "min_interval_s = 1e308"), "limits.min_interval_s: at most"),
        (("min_interval_s = 30.0", "keep_decisions = 100000000"), "limits.keep_decisions: at most"),
    ],
}


@pytest.mark.parametrize("daemon, change, needle", [(d, c, n) for d, cases in CASES.items() for c, n in cases],
                         ids=[f"{d}-{n.split(':')[0]}" for d, cases in CASES.items() for _, n in cases])
def test_values_out_of_sense_are_one_line_naming_the_key(tmp_path, daemon, change, needle):
    (module, *pre), text, check = DAEMONS[daemon]
    assert change[0] in text
    cfg = write(tmp_path, text.replace(*change))
    assert_user_error(run(module, *pre, str(cfg), *check), str(cfg), needle)


@pytest.mark.parametrize("kind", ["file", "fifo", "below a file"])
def test_a_rover_state_directory_that_is_no_directory_is_refused(tmp_path, kind):
    target = tmp_path / "state"
    if kind == "fifo":
        os.mkfifo(target)
    else:
        target.write_text("not a directory\n")
    if kind == "below a file":
        target = target / "rover3"
    cfg = write(tmp_path, ROVER.replace("state_rate_hz = 2.0", f"state_rate_hz = 2.0\nstate_directory = \"{target}\""))
    out = run("rover.daemon", "--config", str(cfg))
    assert_user_error(out, "state_directory", "not a directory")


def test_a_rover_state_directory_that_is_a_socket_is_refused(tmp_path):
    path = tmp_path / "s"
    with socket.socket(socket.AF_UNIX) as sock:
        sock.bind(str(path))
        text = ROVER.replace("state_rate_hz = 2.0", f"state_rate_hz = 2.0\nstate_directory = \"{path}\"")
        cfg = write(tmp_path, text)
        assert_user_error(run("rover.daemon", "--config", str(cfg), "--check", "--offline"), "a socket")


def test_a_new_daemon_needs_only_its_table(tmp_path, capsys):
    """The module docstring's example: a schema, the kit's checks and its command-line tail."""
    from planning.inputs import read_toml

    schema = {"": {"fleet": str, "world": str, "rate_hz": (int, float)},
              "zenoh": {"mode": str, "listen": list, "connect": list}}

    def load(path: str) -> tuple:
        data = read_toml(path, what="x configuration", max_bytes=4096)

        def fail(key, message):
            return SightlinkError(f"{path}: {key}: {message}")

        kit.check_schema(data, schema, fail, own=("xbee",))
        return (kit.fleet_name(data["fleet"], fail), kit.world_name(data["world"], Path(path).parent),
                kit.rate(data.get("rate_hz", 1.0), "rate_hz", fail, hi=10),
                kit.zenoh_settings(data.get("zenoh", {}), fail))

    def cli(argv: list[str]) -> int:
        args = kit.daemon_parser("sightlink-x", "x", "/etc/sightlink/x.toml", "x").parse_args(argv)
        return kit.run_cli("sightlink-x", lambda: len(load(args.config)) - 4)

    cfg = tmp_path / "x.toml"
    cfg.write_text('fleet = "f"\nworld = "maps/w.geojson"\n[zenoh]\nconnect = ["127.0.0.1:7447"]\n')
    fleet, world, hz, zenoh = load(str(cfg))
    assert (fleet, world, hz) == ("f", str(tmp_path / "maps" / "w.geojson"), 1.0)
    assert zenoh.connect == ("tcp/127.0.0.1:7447",)
    assert cli(["--config", str(cfg)]) == 0
    for text, needle in [('fleet = "f"\nworld = "w"\nrate = 1\n', "rate: unknown key"),
                         ('fleet = "f"\nworld = "w"\n[zenoh]\nlisten = 1\n', "zenoh.listen: expected a list"),
                         ('fleet = "f"\nworld = "w"\n[zenoh]\nlisten = ["nowhere"]\n', "zenoh: not a zenoh endpoint"),
                         ('fleet = "f"\nworld = "w"\nrate_hz = 1e-3\n[zenoh]\nlisten = ["127.0.0.1:1"]\n',
                          "rate_hz: at least 0.01 Hz"),
                         ('fleet = "f"\nworld = "w"\n[zenhoe]\n', "[zenhoe]: unknown section (known: zenoh, xbee)")]:
        cfg.write_text(text)
        capsys.readouterr()
        assert cli(["--config", str(cfg)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"sightlink-x: error: {cfg}: ") and needle in err, err
