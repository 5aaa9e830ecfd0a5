"""End to end on loopback: `sightlink-sim vehicle` + `sightlink-rover` + Zenoh + `sightlink-gs fleet`.

Real processes and sockets on 127.0.0.1 with ports picked at run time. The vehicle's position
is read independently of the daemon, by an observer MAVLink connection to the simulator.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from comms.auth import Signer
from comms.codec import split_order
from comms.fleet import fleet_client
from comms.messages import RelocationOrder
from comms.zenoh_transport import ZenohSettings
from planning.world import load_world
from rover.autopilot import Autopilot, Mode
from rover.config import config_text

WORLD = "field"  # 100 m square, one obstacle spanning (36..70, 30..68)
START = (10.0, 10.0)
SPEEDUP = "6"
FLEET = "sitl"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout: float, what: str, interval: float = 0.1):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out waiting for {what}")


class Rig:
    """One simulator + one daemon, and ways to look at and talk to them."""

    def __init__(self, tmp: Path, method: str = "guided") -> None:
        self.tmp = tmp
        self.sim_port = free_port()
        self.zenoh_port = free_port()
        self.gs_port = free_port()  # a ground station that listens; the daemon connects to it
        self.key = os.urandom(32)
        self.key_file = tmp / "fleet.key"
        self.key_file.write_text(self.key.hex())
        self.key_file.chmod(0o600)
        world = load_world(WORLD)
        lat, lon = world.to_geo([START])[0]
        self.home = f"{lat:.8f},{lon:.8f},{world.origin.alt}"
        self.origin = world.origin
        self.config = tmp / "rover.toml"
        self.config.write_text(config_text(
            1, FLEET, WORLD, f"tcp:127.0.0.1:{self.sim_port}", key_file="fleet.key",
            listen=[f"tcp/127.0.0.1:{self.zenoh_port}"], connect=[f"tcp/127.0.0.1:{self.gs_port}"],
            state_rate_hz=5, link_timeout_s=1.5,
            arrival_tolerance_m=1.0, method=method))
        self.notify_path = str(tmp / "notify.sock")
        self.notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.notify.bind(self.notify_path)
        self.notify.settimeout(0.2)
        self.notices: list[str] = []
        self._draining = True
        self._drainer = threading.Thread(target=self._drain, daemon=True)
        self._drainer.start()
        self.sim: subprocess.Popen | None = None
        self.daemon: subprocess.Popen | None = None
        self.observer: Autopilot | None = None

    # processes ------------------------------------------------------------
    def start_sim(self) -> None:
        self.sim = subprocess.Popen(
            [sys.executable, "-m", "sim.cli", "vehicle", "--home", self.home,
             "--listen", f"tcp:127.0.0.1:{self.sim_port}", "--speedup", SPEEDUP],
            stdout=subprocess.DEVNULL, stderr=open(self.tmp / "sim.log", "ab"))

    def start_daemon(self) -> None:
        env = {**os.environ, "NOTIFY_SOCKET": self.notify_path, "WATCHDOG_USEC": "1000000"}
        self.daemon = subprocess.Popen(
            [sys.executable, "-m", "rover.daemon", "-v", "--config", str(self.config)],
            stdout=subprocess.DEVNULL, stderr=open(self.tmp / "rover.log", "ab"), env=env)

    def stop(self) -> None:
        for proc in (self.daemon, self.sim):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
        if self.observer is not None:
            self.observer.close()
        self._draining = False
        self._drainer.join()
        self.notify.close()

    def _drain(self) -> None:
        # read sd_notify datagrams as systemd would, so the daemon's queue never fills
        while self._draining:
            try:
                self.notices += self.notify.recv(4096).decode().split("\n")
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                return

    def read_notices(self) -> list[str]:
        time.sleep(0.3)
        return list(self.notices)

    # looking ----------------------------------------------------------------
    def watch(self) -> Autopilot:
        """A MAVLink observer of the simulator, independent of the daemon."""
        if self.observer is None:
            self.observer = Autopilot(f"tcp:127.0.0.1:{self.sim_port}", origin=self.origin, link_timeout=1.0)
            self.observer.open()
        self.observer.wait_position(timeout=20)
        return self.observer

    def position(self) -> tuple[float, float]:
        s = self.watch().state
        return s.x, s.y

    def gs(self, *args: str, key_file: Path | None = None, timeout: float = 120,
           listen: bool = False) -> subprocess.CompletedProcess:
        where = (["--listen", f"tcp/127.0.0.1:{self.gs_port}"] if listen
                 else ["--connect", f"tcp/127.0.0.1:{self.zenoh_port}"])
        cmd = [sys.executable, "-m", "groundstation.cli", "fleet", *args, *where, "--fleet", FLEET,
               "--key-file", str(key_file or self.key_file)]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)

    def status(self) -> dict | None:
        out = self.gs("status", "--duration", "0.6", "--json", timeout=30)
        assert out.returncode == 0, out.stderr
        vehicles = json.loads(out.stdout)["vehicles"]
        return vehicles[0] if vehicles else None

    def client(self, coro_fn):
        """Run `await coro_fn(client)` with a FleetClient connected to the daemon."""
        async def run():
            settings = ZenohSettings(connect=(f"tcp/127.0.0.1:{self.zenoh_port}",))
            async with fleet_client(FLEET, self.key, settings) as client:
                return await coro_fn(client)
        return asyncio.run(run())


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    r = Rig(tmp_path_factory.mktemp("rover"))
    try:
        r.start_sim()
        r.watch()
        r.start_daemon()
        wait_for(lambda: (st := r.status()) and "autopilot" in st["links"], 30, "the daemon's first state")
        yield r
    finally:
        r.stop()


def still(rig: Rig, seconds: float = 0.6) -> float:
    """How far the vehicle moves in `seconds` (wall clock)."""
    a = rig.position()
    time.sleep(seconds)
    b = rig.position()
    return math.dist(a, b)


def settle(rig: Rig, timeout: float = 15.0) -> None:
    """Wait until the vehicle is at rest: the rig is shared, and a previous test's drive may
    still be braking when the next one starts."""
    deadline = time.monotonic() + timeout
    while still(rig, 0.3) >= 0.01:
        assert time.monotonic() < deadline, "the vehicle never came to rest"


def test_systemd_ready_and_watchdog(rig):
    time.sleep(1.2)  # WATCHDOG_USEC = 1 s: pings every 0.5 s
    notices = rig.read_notices()
    assert "READY=1" in notices
    assert notices.count("WATCHDOG=1") >= 2


def test_goto_reaches_goal(rig):
    goal = (20.0, 80.0)
    out = rig.gs("goto", "1", f"{goal[0]},{goal[1]}", "--json")
    assert out.returncode == 0, out.stdout + out.stderr
    outcome = json.loads(out.stdout)
    assert outcome["status"] == "arrived" and outcome["reached"] == outcome["total"] == 1
    # independent check: the simulator's own position, not the daemon's report
    assert math.dist(rig.position(), goal) <= 1.0 + 0.3
    time.sleep(0.5)  # let it brake
    assert still(rig) < 0.05  # held on arrival
    assert rig.watch().state.mode == Mode.HOLD


def test_multi_waypoint_order_in_parts(rig):
    # 4 waypoints travel as two order parts; the path keeps west of the obstacle
    points = [(22.0, 70.0), (15.0, 60.0), (25.0, 50.0), (20.0, 40.0)]
    out = rig.gs("goto", "1", *(f"{x},{y}" for x, y in points), "--json")
    outcome = json.loads(out.stdout)
    assert out.returncode == 0 and outcome["status"] == "arrived", out.stdout + out.stderr
    assert outcome["reached"] == 4
    assert math.dist(rig.position(), points[-1]) <= 1.3


def _refused_without_moving(rig, run) -> dict:
    settle(rig)
    before = rig.position()
    rejected_before = rig.status()["rejected"]
    result = run()
    time.sleep(0.5)
    assert math.dist(before, rig.position()) < 0.05, "the vehicle moved"
    assert rig.watch().state.mode != Mode.GUIDED
    return {"result": result, "rejected_delta": rig.status()["rejected"] - rejected_before}


def test_forged_order_is_dropped(rig):
    bad = rig.tmp / "wrong.key"
    bad.write_text(os.urandom(32).hex())
    bad.chmod(0o600)
    r = _refused_without_moving(rig, lambda: rig.gs("goto", "1", "80,20", "--json", key_file=bad))
    out = r["result"]
    assert out.returncode == 1
    outcome = json.loads(out.stdout)
    assert outcome["status"] == "dropped" and outcome["reason"] == "bad tag"
    assert r["rejected_delta"] >= 1


def test_order_into_obstacle_is_refused(rig):
    r = _refused_without_moving(rig, lambda: rig.gs("goto", "1", "50,50", "--json"))
    outcome = json.loads(r["result"].stdout)
    assert outcome["status"] == "refused" and outcome["reason"] == "waypoint_in_obstacle"
    # a free goal behind the obstacle: the leg crosses it
    r = _refused_without_moving(rig, lambda: rig.gs("goto", "1", "80,45", "--json"))
    outcome = json.loads(r["result"].stdout)
    assert outcome["status"] == "refused" and (outcome["reason"], outcome["index"]) == ("leg_blocked", 0)


def test_expired_order_is_refused(rig):
    async def send(client):
        return await client.send_order(1, [(15.0, 45.0)], expiry_s=-1.0)
    outcome = _refused_without_moving(rig, lambda: rig.client(send))["result"]
    assert (outcome.status, outcome.reason) == ("refused", "expired")


def test_replayed_order_is_dropped(rig):
    here = rig.position()
    near = (round(here[0] + 4.0, 1), here[1])

    async def go_and_record(client):
        outcome = await client.send_order(1, [near], arrive_timeout=60)
        return outcome, list(client.last_frames)

    outcome, frames = rig.client(go_and_record)
    assert outcome.status == "arrived"
    assert len(frames) == 1

    async def replay(client):
        # the same bytes again, and the same order re-signed with an old timestamp
        again = await client.send_raw(1, frames[0])
        old = Signer(rig.key, 0xFF01).seal(split_order(RelocationOrder(77, 1, (here,), 2**47))[0],
                                           timestamp_ms=int(time.time() * 1000) - 120_000)
        stale = await client.send_raw(1, old)
        return again, stale

    # drive back to where the recorded order started, so a replay would move the vehicle
    out = rig.gs("goto", "1", f"{here[0]},{here[1]}", "--json")
    assert json.loads(out.stdout)["status"] == "arrived"
    r = _refused_without_moving(rig, lambda: rig.client(replay))
    again, stale = r["result"]
    assert [(x.ok, x.payload) for x in again] == [(False, b"replay")]
    assert [(x.ok, x.payload) for x in stale] == [(False, b"stale")]
    assert r["rejected_delta"] >= 2


def test_fleet_status_table(rig):
    out = rig.gs("status", "--once")
    assert out.returncode == 0
    lines = out.stdout.splitlines()
    assert lines[0] == f"fleet {FLEET}: 1 vehicle(s)"
    assert lines[2].split()[0] == "1"


def test_one_client_can_follow_an_order_and_watch_the_fleet_at_once(rig):
    x, y = rig.position()

    async def both(client):
        watching = asyncio.create_task(client.collect_states(2.5))
        outcome = await client.send_order(1, [(x, y + 3.0)], arrive_timeout=60)
        return outcome, await watching

    outcome, states = rig.client(both)
    assert outcome.status == "arrived" and outcome.state is not None
    assert math.dist((outcome.state.x, outcome.state.y), (x, y + 3.0)) <= 1.3
    assert 1 in states


def test_zenoh_link_loss_is_survived(rig):
    # a ground station that listens, goes away and comes back: the daemon reconnects to it
    for _ in range(2):
        out = rig.gs("status", "--duration", "4", "--json", listen=True, timeout=30)
        vehicles = json.loads(out.stdout)["vehicles"]
        assert [v["vehicle_id"] for v in vehicles] == [1], out.stdout + out.stderr
        assert "zenoh" in vehicles[0]["links"]
        time.sleep(1.0)
    assert rig.daemon.poll() is None


def test_simulator_restart_is_survived(rig):
    assert rig.status()["autopilot_link_losses"] == 0
    rig.sim.kill()
    rig.sim.wait()
    down = wait_for(lambda: (st := rig.status()) and "autopilot" not in st["links"] and st, 20,
                    "the state to report the autopilot link down")
    assert down["autopilot_link_losses"] >= 1
    assert rig.daemon.poll() is None
    rig.start_sim()
    up = wait_for(lambda: (st := rig.status()) and "autopilot" in st["links"] and st, 30,
                  "the state to report the autopilot link back")
    assert up["autopilot_link_losses"] >= 1
    # and it drives again (the new simulator starts at home)
    out = rig.gs("goto", "1", "15,20", "--json")
    assert json.loads(out.stdout)["status"] == "arrived", out.stdout + out.stderr


def test_sigterm_holds_the_vehicle(rig):
    out = rig.gs("goto", "1", "20,85", "--no-wait", "--json")
    assert json.loads(out.stdout)["status"] == "accepted", out.stdout + out.stderr
    wait_for(lambda: rig.watch().state.mode == Mode.GUIDED and (rig.watch().state.groundspeed or 0) > 0.5,
             10, "the vehicle to drive")
    rig.daemon.send_signal(signal.SIGTERM)
    assert rig.daemon.wait(15) == 0
    assert rig.watch().state.mode == Mode.HOLD
    time.sleep(0.5)  # let it brake
    assert still(rig) < 0.05
    assert "STOPPING=1" in rig.read_notices()


def test_mission_upload_order(tmp_path):
    r = Rig(tmp_path, method="mission")
    try:
        r.start_sim()
        r.watch()
        r.start_daemon()
        wait_for(lambda: (st := r.status()) and "autopilot" in st["links"], 30, "the daemon's first state")
        points = [(20.0, 30.0), (15.0, 50.0), (25.0, 70.0), (30.0, 85.0)]
        out = r.gs("goto", "1", *(f"{x},{y}" for x, y in points), "--json")
        outcome = json.loads(out.stdout)
        assert outcome["status"] == "arrived" and outcome["reached"] == 4, out.stdout + out.stderr
        assert math.dist(r.position(), points[-1]) <= 1.3
        # the autopilot holds the mission we sent: read it back independently (item 0 is home)
        items = r.watch().download_mission()
        got = [r.watch().to_xy(i.lat, i.lon) for i in items[1:]]
        assert len(got) == 4
        assert all(math.dist(a, b) < 0.05 for a, b in zip(got, points))
    finally:
        r.stop()
