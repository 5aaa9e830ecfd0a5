"""examples/watch_fleet.py and examples/send_order.py against a live rover: a sim vehicle and
`sightlink-rover` on loopback Zenoh, the examples run as the user runs them. The rover runs
as the base install has it: none of the extras' modules can be imported (hidden from its
process), with a roster, so its live network and local recovery run too.

Also the README's word on key expressions: `sightlink/@v1/<fleet>/**` hears the fleet, `**`
hears nothing (`@v1` is a verbatim chunk).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from comms.auth import Role, security_table
from comms.zenoh_transport import ZenohSettings
from planning.loaders import load_world
from rover.config import config_text

from helpers import free_port, stop_processes

REPO = Path(__file__).resolve().parents[1]
FIELD = load_world("field")
NOT_IN_THE_BASE_INSTALL = ["numba", "llvmlite", "matplotlib", "simpy", "mcap", "networkx", "yaml", "cv2"]


@contextlib.contextmanager
def _live_rover(tmp: Path):
    """(zenoh endpoint, keys directory) of vehicle 1, a sim vehicle at (10, 10) in `field`, with
    identities issued as the user issues them (`sightlink-gs fleet keys`)."""
    keys = tmp / "keys"
    issued = subprocess.run([sys.executable, "-m", "groundstation.cli", "fleet", "keys", "--fleet", "demo",
                             "--rovers", "1", "--units", "10", "--stations", "65280", "--out", str(keys)],
                            cwd=REPO, capture_output=True, text=True, timeout=60)
    assert issued.returncode == 0, issued.stdout + issued.stderr
    lat, lon = FIELD.to_geo([(10.0, 10.0)])[0]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    sim = subprocess.Popen([sys.executable, "-m", "sim.cli", "vehicle", "--home", f"{lat:.9f},{lon:.9f},0",
                            "--listen", "tcp:127.0.0.1:0", "--sysid", "1", "--arm-delay", "0"], cwd=REPO,
                           env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    procs = [sim]
    try:
        address = sim.stdout.readline().split()[-1]
        port = free_port()
        cfg = tmp / "rover.toml"
        cfg.write_text(config_text(1, "demo", "field", address, security=security_table(keys, 1, Role.ROVER),
                                   listen=[f"tcp/127.0.0.1:{port}"], state_rate_hz=4.0, arrival_tolerance_m=1.0,
                                   tables={"roster": {"vehicles": [1], "units": [10]}}))
        base_install = (f"import sys\nfor m in {NOT_IN_THE_BASE_INSTALL!r}: sys.modules[m] = None\n"
                        f"from rover.cli import main\nsys.exit(main(['--config', {str(cfg)!r}]))")
        with open(tmp / "rover.log", "w") as log:
            procs.append(subprocess.Popen([sys.executable, "-c", base_install], cwd=REPO,
                                          env=env, stdout=subprocess.DEVNULL, stderr=log))
        yield f"tcp/127.0.0.1:{port}", keys
    finally:
        stop_processes(procs)


def _example(name: str, *args: str, timeout: float = 90) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "examples" / name), *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def _heard(endpoint: str, key_expr: str, seconds: float) -> int:
    count = 0

    def on_sample(sample) -> None:
        nonlocal count
        count += 1

    with zenoh.open(ZenohSettings(connect=(endpoint,)).config()) as session:
        session.declare_subscriber(key_expr, on_sample)
        time.sleep(seconds)
    return count


@pytest.mark.slow
def test_watch_then_order(tmp_path):
    with _live_rover(tmp_path) as (endpoint, keys):
        public = ("--roster", str(keys / "roster.json"), "--authority", str(keys / "authority.pub"))
        deadline = time.monotonic() + 60  # the daemon's start, on a busy machine
        while _heard(endpoint, "sightlink/@v1/**", 1.0) == 0:
            assert time.monotonic() < deadline, (tmp_path / "rover.log").read_text()[-2000:]
        # the watcher holds public files only: no identity, no authority key
        watch = _example("watch_fleet.py", "--fleet", "demo", *public, "--connect", endpoint, "--duration", "8")
        assert watch.returncode == 0, watch.stderr
        states = [line for line in watch.stdout.splitlines() if line.startswith("sightlink/@v1/demo/vehicle/1/state")]
        assert len(states) >= 4, watch.stdout + watch.stderr
        assert "VehicleState(vehicle_id=1" in states[-1]
        # the verbatim chunk: a key expression that does not spell @v1 hears nothing of the fleet
        assert _heard(endpoint, "**", 2.0) == 0
        assert _heard(endpoint, "sightlink/**", 2.0) == 0
        order = _example("send_order.py", "--fleet", "demo", "--identity", str(keys / "gs-65280.key"), *public,
                         "--connect", endpoint, "1", "18,12")
        assert order.returncode == 0, order.stdout + order.stderr
        outcome = json.loads(order.stdout.strip().splitlines()[-1])
        assert outcome["status"] == "arrived" and outcome["vehicle_id"] == 1
        x, y = outcome["state"]["x"], outcome["state"]["y"]
        assert abs(x - 18) < 3.5 and abs(y - 12) < 3.5
    log = (tmp_path / "rover.log").read_text()
    assert "Traceback" not in log and "ModuleNotFoundError" not in log, log[-3000:]


def test_examples_are_short():
    for name in ("watch_fleet.py", "send_order.py"):
        text = (REPO / "examples" / name).read_text()
        body = text.split('"""', 2)[2]
        code = [line for line in body.splitlines() if line.strip() and not line.strip().startswith("#")]
        assert len(code) <= 40, (name, len(code))
        assert re.search(r"^def main\(|^async def main\(", body, re.M) and 'if __name__ == "__main__":' in body
