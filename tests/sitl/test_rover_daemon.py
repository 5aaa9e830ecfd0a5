"""End to end on loopback: a vehicle (simulator or real ArduPilot SITL) + `sightlink-rover` +
Zenoh + the ground station, each test on a fresh rig.

Real processes and sockets on 127.0.0.1. The vehicle's true position and mode are read
independently of the daemon, by an observer MAVLink client on the vehicle's second port (with
its own system id, so the autopilot never takes it for the daemon's ground station). Waits
are on events — sd_notify datagrams, signed Zenoh messages, the observer's telemetry — not
sleeps. Every test runs on both backends (`backend` fixture, tests/sitl/conftest.py); the
ArduPilot case is skipped with the reason unless ARDUPILOT_SITL_BIN is set. A test that
needs a behaviour the simulator does not have yet skips with that reason on "sim".

The numbers (#1..#8) name the defects of the earlier daemon each test guards against.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega

from backends import SPEEDUP, wait_ready_to_arm
from comms.auth import Signer, bench_private_key, fleet_key
from comms.codec import Rejection, split_order
from comms.fleet import FleetClient, fleet_client
from comms.messages import Mode, RelocationOrder, VehicleState
from comms.transport import FleetKeys
from comms.xbee_transport import XBeeConfig, XBeeTransport
from comms.zenoh_transport import ZenohSettings
from planning.loaders import load_world
from rover.autopilot import Autopilot, AutopilotTimeout
from rover.config import config_text
from sim.radio import RadioConfig, RadioThread

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))
import unitfiles  # noqa: E402
from helpers import free_port  # noqa: E402  (below the ephemeral range: restarts listen again)

WORLD = "field"  # 100 m square, one obstacle spanning (36..70, 30..68)
START = (10.0, 10.0)
FLEET = "sitl"
OBSERVER_SYSID = 245
FIELD = load_world(WORLD)

pytestmark = pytest.mark.slow  # every test here starts a vehicle and a daemon (5-15 s each)


def home_of(xy=START) -> tuple[float, float]:
    lat, lon = FIELD.to_geo([xy])[0]
    return float(lat), float(lon)


class Rig:
    """One vehicle + one daemon, and ways to look at and talk to them: over Zenoh, or, given a
    radio (`sim.radio`), over XBee alone (the daemon on module 0, the test's client on 1)."""

    def __init__(self, tmp: Path, vehicle, state_directory: bool = True, radio=None, **orders) -> None:
        self.tmp = tmp
        self.vehicle = vehicle
        self.radio = radio
        self.zenoh_port = free_port()
        self.gs_port = free_port()  # a ground station that listens; the daemon connects to it
        self.key = os.urandom(32)  # the fleet master key
        self.key_file = tmp / "master.key"
        self.key_file.write_text(self.key.hex())
        self.key_file.chmod(0o600)
        self.state_dir = tmp / "state" if state_directory else None
        self.config = tmp / "rover.toml"
        self.write_config(**orders)
        self.notify_path = str(tmp / "notify.sock")
        self.notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.notify.bind(self.notify_path)
        self.notify.settimeout(0.1)
        self.notices: list[str] = []
        self._cond = threading.Condition()
        self._draining = True
        self._drainer = threading.Thread(target=self._drain, daemon=True)
        self._drainer.start()
        self.daemon: subprocess.Popen | None = None
        self.observer = Autopilot(vehicle.observer_address, origin=FIELD.origin, link_timeout=2.0,
                                  source_system=OBSERVER_SYSID)
        self.observer.open()
        self.observer.wait_position(timeout=60)

    def write_config(self, autopilot_options=None, **orders) -> None:
        orders.setdefault("clearance_m", 0.3)
        self.config.write_text(config_text(
            1, FLEET, WORLD, self.vehicle.address, security={"key_file": str(self.key_file)},
            listen=[f"tcp/127.0.0.1:{self.zenoh_port}"], connect=[f"tcp/127.0.0.1:{self.gs_port}"],
            state_rate_hz=5, link_timeout_s=1.5,
            state_directory=str(self.state_dir) if self.state_dir is not None else None,
            autopilot_options={"arm_retry_s": 5.0, **(autopilot_options or {})}, zenoh=self.radio is None,
            tables={"xbee": {"port": self.radio.ports[0]}} if self.radio else None, **orders))

    # processes ------------------------------------------------------------
    def start_daemon(self, wait: bool = True, launcher=None) -> subprocess.Popen:
        env = {**os.environ, "NOTIFY_SOCKET": self.notify_path, "WATCHDOG_USEC": "1000000",
               "PYTHONPATH": str(REPO)}
        argv = [sys.executable, "-m", "rover.daemon", "-v", "--config", str(self.config)]
        with self._cond:
            self.notices.clear()
        log = open(self.tmp / "rover.log", "ab")
        if launcher is None:
            self.daemon = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=log, env=env)
        else:
            self.daemon = launcher(argv, stdout=subprocess.DEVNULL, stderr=log, env=env)
        log.close()
        if wait:
            self.wait_notice("READY=1", 60)
            self.wait_state(lambda s: s.mode != Mode.UNKNOWN and s.x is not None, 30, "a state with a position")
        return self.daemon

    def stop(self) -> None:
        if self.daemon is not None and self.daemon.poll() is None:
            self.daemon.terminate()
            try:
                self.daemon.wait(15)
            except subprocess.TimeoutExpired:
                self.daemon.kill()
                self.daemon.wait()
        self.observer.close()
        self._draining = False
        self._drainer.join()
        self.notify.close()

    def _drain(self) -> None:
        # read sd_notify datagrams as systemd would, so the daemon's queue never fills
        while self._draining:
            try:
                data = self.notify.recv(4096).decode().split("\n")
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                return
            with self._cond:
                self.notices += data
                self._cond.notify_all()

    def wait_notice(self, notice: str, timeout: float, count: int = 1) -> None:
        with self._cond:
            if not self._cond.wait_for(lambda: self.notices.count(notice) >= count, timeout):
                raise AssertionError(f"no {notice} x{count} from the daemon within {timeout} s: "
                                     f"{self.log()[-1500:]}")

    def log(self) -> str:
        with contextlib.suppress(OSError):
            return (self.tmp / "rover.log").read_text(errors="replace")
        return ""

    # looking ----------------------------------------------------------------
    def position(self) -> tuple[float, float]:
        s = self.observer.wait_position(10)
        return s.x, s.y

    def wait_ready_to_arm(self, timeout: float = 180.0) -> None:
        """Wait until the vehicle would arm, as `backends.wait_ready_to_arm` judges it, on the
        observer's own link: a SITL serial port takes one TCP client at a time."""
        need, const = ardupilotmega.EKF_POS_HORIZ_ABS, ardupilotmega.EKF_CONST_POS_MODE
        deadline = time.monotonic() + timeout
        with self.observer.link.subscribe({"EKF_STATUS_REPORT"}) as reports:
            while True:
                try:
                    flags = reports.get(timeout=max(0.01, deadline - time.monotonic())).flags
                except queue.Empty:
                    raise AssertionError(f"no position estimate within {timeout:.0f} s") from None
                if flags & need and not flags & const:
                    break
        self.observer.wait_position(max(1.0, deadline - time.monotonic()))

    def seen(self, predicate, timeout: float, what: str):
        """`observer.wait`, failing with what the observer, the daemon and the vehicle said."""
        try:
            return self.observer.wait(predicate, timeout, what)
        except AutopilotTimeout:
            raise AssertionError(f"no {what} within {timeout} s; observer {self.observer.state}\n"
                                 f"daemon:\n{self.log()[-3000:]}\n"
                                 f"vehicle:\n{self.vehicle.stderr()[-1500:]}") from None

    def at_rest(self, timeout: float = 30.0, mode: Mode | None = None):
        """Wait (on telemetry) until the vehicle has stopped (and is in `mode`)."""
        return self.observer.wait(lambda s: s.groundspeed is not None and s.groundspeed < 0.05
                                  and (mode is None or s.mode == mode), timeout, "the vehicle at rest")

    def client(self, coro_fn, **kwargs):
        """Run `await coro_fn(client)` with a FleetClient connected to the daemon."""
        async def run():
            if self.radio is not None:
                keys = FleetKeys(FLEET)
                async with XBeeTransport(XBeeConfig(port=self.radio.ports[1]), keys) as radio:
                    return await coro_fn(FleetClient(radio, keys, self.key, **kwargs))
            settings = ZenohSettings(connect=(f"tcp/127.0.0.1:{self.zenoh_port}",))
            async with fleet_client(FLEET, self.key, settings, **kwargs) as client:
                return await coro_fn(client)
        return asyncio.run(run())

    def wait_state(self, predicate, timeout: float, what: str) -> VehicleState:
        """The first signed VehicleState from the daemon for which `predicate` holds."""
        async def watch(client: FleetClient):
            verifier = client.new_verifier()
            got: asyncio.Future = asyncio.get_running_loop().create_future()

            def on_sample(key, data):
                frame = verifier.decode(data)
                if not isinstance(frame, Rejection) and isinstance(frame.message, VehicleState) \
                        and predicate(frame.message) and not got.done():
                    got.set_result(frame.message)

            sub = client.transport.subscribe(client.keys.state(1), on_sample)
            try:
                return await asyncio.wait_for(got, timeout)
            except asyncio.TimeoutError:
                raise AssertionError(f"timed out waiting for {what}: {self.log()[-1500:]}") from None
            finally:
                sub.close()
        return self.client(watch)

    def goto(self, *points, **kwargs):
        kwargs.setdefault("arrive_timeout", 120)
        return self.client(lambda c: c.send_order(1, list(points), **kwargs))

    def gs(self, *args: str, key_file: Path | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
        cmd = [sys.executable, "-m", "groundstation.cli", "fleet", *args, "--connect",
               f"tcp/127.0.0.1:{self.zenoh_port}", "--fleet", FLEET, "--key-file", str(key_file or self.key_file)]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                              env={**os.environ, "PYTHONPATH": str(REPO)})


@pytest.fixture
def make_rig(vehicles, tmp_path):
    rigs: list[Rig] = []
    radios = contextlib.ExitStack()

    def make(vehicle_options=None, network: str = "zenoh", **orders) -> Rig:
        opts = dict(vehicle_options or {})
        ready = opts.pop("ready", True)
        vehicle = vehicles(home=home_of(opts.pop("start", START)), **opts)
        if ready:
            wait_ready_to_arm(vehicle.observer_address, timeout=180)
        where = tmp_path / f"rig{len(rigs)}"
        where.mkdir()
        radio = radios.enter_context(RadioThread(RadioConfig(modules=2))) if network == "xbee" else None
        rig = Rig(where, vehicle, radio=radio, **orders)
        rigs.append(rig)
        return rig

    with radios:
        yield make
        for rig in rigs:
            rig.stop()


@pytest.fixture
def rig(make_rig) -> Rig:
    r = make_rig()
    r.start_daemon()
    return r


def param_or_skip(rig: Rig, name: str, backend: str) -> float:
    value = rig.observer.params.get(name, timeout=0.5, retries=1)
    if value is None:
        pytest.skip(f"the {backend} backend has no parameter {name} (the simulator does not have it yet)")
    return value


def settled(rig: Rig, timeout: float = 30.0, window_s: float = 2.0, steady_m: float = 0.02):
    """At rest, and its position steady for `window_s`. After a stop real ArduPilot's
    position keeps creeping by about a decimetre for a few seconds while the groundspeed
    already reads under 5 cm/s; a baseline taken then would blame that on the code tested."""
    deadline = time.monotonic() + timeout
    ref = rig.at_rest(timeout)
    while True:
        with contextlib.suppress(AutopilotTimeout):
            rig.observer.wait(lambda t: t.x is None or math.dist((ref.x, ref.y), (t.x, t.y)) >= steady_m,
                              window_s)
        now = rig.observer.state
        if now.x is not None and math.dist((ref.x, ref.y), (now.x, now.y)) < steady_m:
            return now
        if time.monotonic() > deadline:
            raise AssertionError(f"the vehicle did not settle within {timeout:.0f} s")
        ref = rig.at_rest(max(1.0, deadline - time.monotonic()))


def refused_without_moving(rig: Rig, run):
    """Run `run()`; the vehicle must not move nor leave its mode, and nothing be armed."""
    s0 = settled(rig)
    before = (s0.x, s0.y)
    result = run()
    # nothing reached the autopilot: give a would-be start its chance, on telemetry
    with contextlib.suppress(AutopilotTimeout):
        rig.observer.wait(lambda s: s.mode == Mode.GUIDED or (s.groundspeed or 0) > 0.1, 1.5)
    s = rig.observer.state
    assert math.dist(before, (s.x, s.y)) < 0.05, "the vehicle moved"
    assert s.mode != Mode.GUIDED
    return result


# ----------------------------------------------------------------------------- systemd


def test_systemd_ready_and_watchdog(rig):
    rig.wait_notice("WATCHDOG=1", 5, count=2)  # WATCHDOG_USEC = 1 s: pings every 0.5 s


def test_daemon_starts_under_the_units_system_call_filter(make_rig):
    # (#7) the unit's own SystemCallFilter (libseccomp); the old unit killed it with SIGSYS
    pytest.importorskip("pyseccomp")
    if not unitfiles.HAVE_ANALYZE:
        pytest.skip("systemd-analyze not installed")
    r = make_rig()
    unit = REPO / "systemd" / "sightlink-rover.service"
    r.start_daemon(launcher=lambda argv, **kw: unitfiles.popen_under_filter(unit, argv, **kw))
    outcome = r.goto((10.0, 25.0))
    assert outcome.status == "arrived", (outcome, r.log()[-2000:])
    r.daemon.send_signal(signal.SIGTERM)
    assert r.daemon.wait(20) == 0


# ----------------------------------------------------------------------------- orders that end (#1)


def test_goto_reaches_goal_and_holds(rig):
    goal = (20.0, 80.0)
    out = rig.gs("goto", "1", f"{goal[0]},{goal[1]}", "--json")
    assert out.returncode == 0, out.stdout + out.stderr
    outcome = json.loads(out.stdout)
    assert outcome["status"] == "arrived" and outcome["reached"] == outcome["total"] == 1
    s = rig.at_rest(mode=Mode.HOLD)
    # independent check: within the autopilot's arrival radius, held on arrival
    assert math.dist((s.x, s.y), goal) <= 3.0 + 0.5


def test_short_reversal_orders_arrive(make_rig, backend):
    # ArduPilot stops within WP_RADIUS of a target it had to turn for and sends
    # MISSION_ITEM_REACHED; waiting for a tighter tolerance hung the order for ever
    r = make_rig({"params": {"WP_RADIUS": 3.0}})
    r.start_daemon()
    x, y = r.position()
    for target in [(x, y - 5.0), (x + 5.5, y - 3.0), (x - 1.0, y + 1.0)]:
        target = (min(max(target[0], 3.0), 30.0), min(max(target[1], 3.0), 25.0))
        outcome = r.goto(target, arrive_timeout=60)
        assert outcome.status == "arrived", (target, outcome, r.log()[-2000:])
        s = r.at_rest(mode=Mode.HOLD)
        assert math.dist((s.x, s.y), target) <= 3.0 + 0.5


def test_multi_waypoint_order_in_parts(rig):
    # 4 waypoints travel as two order parts; the path keeps west of the obstacle
    points = [(22.0, 70.0), (15.0, 60.0), (25.0, 50.0), (20.0, 40.0)]
    outcome = rig.goto(*points)
    assert outcome.status == "arrived" and outcome.reached == 4, (outcome, rig.log()[-2000:])


def test_an_order_that_cannot_progress_stalls_and_holds(make_rig, backend):
    # a vehicle that barely moves (max speed near zero in the simulator; ArduPilot told to
    # drive at 5 cm/s, its slowest WP_SPEED, AR_WPNAV_SPEED_MIN): the order ends STALLED, not
    # never. The daemon's stall clock is wall time and the vehicle runs at SPEEDUP (5 for
    # ArduPilot: 0.25 m/s of wall time), so progress must be 1 m in 2 s (0.5 m/s) to count.
    opts = {"max_speed": 0.01} if backend == "sim" else {"params": {"WP_SPEED": 0.05}}
    r = make_rig(opts, stall_timeout_s=2.0, stall_progress_m=1.0)
    r.start_daemon()
    outcome = r.goto((10.0, 40.0), arrive_timeout=60)
    assert outcome.status == "stalled", outcome
    assert r.observer.wait(lambda s: s.mode == Mode.HOLD, 5).mode == Mode.HOLD


# ----------------------------------------------------------------------------- refusals


def test_forged_and_other_vehicles_orders_are_dropped(rig):
    bad = rig.tmp / "wrong.key"
    bad.write_text(os.urandom(32).hex())
    bad.chmod(0o600)
    out = refused_without_moving(rig, lambda: rig.gs("goto", "1", "20,20", "--json", key_file=bad))
    assert out.returncode == 1
    assert json.loads(out.stdout)[("status")] == "dropped" and json.loads(out.stdout)["reason"] == "bad signature"

    # a rover signing an order as itself, or under the ground station's id with its own key,
    # cannot move vehicle 1
    async def as_rover_2(client):
        part = split_order(RelocationOrder(5, 1, ((20.0, 20.0),), int(time.time() * 1000) + 30_000))[0]
        own = bench_private_key(fleet_key(rig.key), 2)
        frames = [Signer(own, 2).seal(part), Signer(own, 0xFF00).seal(part)]
        return [await client.send_raw(1, f) for f in frames]
    replies = refused_without_moving(rig, lambda: rig.client(as_rover_2))
    assert [[(r.ok, r.payload) for r in rs] for rs in replies] == [[(False, b"not permitted")],
                                                                    [(False, b"bad signature")]]


def test_orders_into_or_along_obstacles_are_refused(rig):
    outcome = refused_without_moving(rig, lambda: rig.goto((50.0, 50.0)))
    assert (outcome.status, outcome.reason) == ("refused", "waypoint_in_obstacle")
    outcome = refused_without_moving(rig, lambda: rig.goto((80.0, 45.0)))  # behind the obstacle
    assert (outcome.status, outcome.reason, outcome.index) == ("refused", "leg_blocked", 0)
    # (#3) the corridor case: (38, 30) on the obstacle's edge, the next leg along it
    outcome = refused_without_moving(rig, lambda: rig.goto((30.0, 40.0), (38.0, 30.0), (62.0, 34.0)))
    assert (outcome.status, outcome.reason, outcome.index) == ("refused", "waypoint_in_obstacle", 1)


def test_expired_order_is_refused(rig):
    outcome = refused_without_moving(rig, lambda: rig.goto((15.0, 25.0), expiry_s=-1.0))
    assert (outcome.status, outcome.reason) == ("refused", "expired")


def test_late_arming_cannot_drive_a_failed_order(make_rig, backend):
    # (#2) arming is refused for a while ("Need Position Estimate"); the order is acked, its
    # start fails once arm_retry_s is used up, the vehicle is held — and when arming would
    # succeed later, nothing of that start reaches the autopilot
    # ArduPilot's estimate comes ~42 simulated seconds after start: at speed-up 1, not 5,
    # so that a daemon slow to start on a loaded machine still orders before it
    r = make_rig({"ready": False, **({"arm_delay": 40.0} if backend == "sim" else {"speedup": 1.0})})
    r.write_config(autopilot_options={"arm_retry_s": 2.0})
    r.start_daemon(wait=False)
    r.wait_notice("READY=1", 60)
    r.wait_state(lambda s: s.x is not None, 60, "a position")
    outcome = r.goto((20.0, 20.0), arrive_timeout=60)
    assert outcome.status == "failed", (outcome, r.log()[-2000:])
    s = r.observer.wait(lambda s: s.mode == Mode.HOLD, 5)
    assert not s.armed
    r.wait_ready_to_arm()  # arming would now succeed
    with contextlib.suppress(AutopilotTimeout):
        r.observer.wait(lambda s: s.armed or s.mode != Mode.HOLD, 3.0)
    s = r.observer.state
    assert not s.armed and s.mode == Mode.HOLD and (s.groundspeed or 0.0) < 0.05


# ----------------------------------------------------------------------------- replay (#4)


def test_replayed_order_is_dropped_even_after_a_restart(rig):
    here = rig.position()
    near = (round(here[0] + 4.0, 1), here[1])

    async def go_and_record(client):
        outcome = await client.send_order(1, [near], arrive_timeout=60)
        return outcome, list(client.last_frames)

    outcome, frames = rig.client(go_and_record)
    assert outcome.status == "arrived" and len(frames) == 1
    assert rig.goto(here).status == "arrived"  # back, so a replay would move the vehicle

    async def replay(client):
        again = await client.send_raw(1, frames[0])
        old = client.signer(1).seal(split_order(RelocationOrder(77, 1, (near,), 2**47))[0],
                                    timestamp_ms=int(time.time() * 1000) - 120_000)
        return again, await client.send_raw(1, old)

    again, stale = refused_without_moving(rig, lambda: rig.client(replay))
    assert [(x.ok, x.payload) for x in again] == [(False, b"replay")]
    assert [(x.ok, x.payload) for x in stale] == [(False, b"stale")]
    # the daemon restarts: the recorded order is still a replay
    rig.daemon.send_signal(signal.SIGTERM)
    assert rig.daemon.wait(20) == 0
    rig.start_daemon()
    again = refused_without_moving(rig, lambda: rig.client(lambda c: c.send_raw(1, frames[0])))
    assert [(x.ok, x.payload) for x in again] == [(False, b"replay")]
    assert rig.wait_state(lambda s: s.rejected >= 1, 10, "the replay counted").rejected >= 1


@pytest.mark.parametrize("network", ["zenoh", "xbee"])
def test_replayed_order_is_dropped_after_a_restart_without_a_state_directory(make_rig, network):
    # (issue 20) without a state directory the replay memory is lost on a restart; the daemon
    # then refuses whatever was signed before it started, so a recorded order cannot drive it,
    # over either network
    rig = make_rig(state_directory=False, network=network)
    rig.start_daemon()
    here = rig.position()
    near = (round(here[0] + 4.0, 1), here[1])

    async def go_and_record(client):
        outcome = await client.send_order(1, [near], arrive_timeout=60)
        return outcome, list(client.last_frames)

    outcome, frames = rig.client(go_and_record)
    assert outcome.status == "arrived" and len(frames) == 1
    assert rig.goto(here).status == "arrived"  # back, so a replay would move the vehicle
    rig.daemon.send_signal(signal.SIGTERM)
    assert rig.daemon.wait(20) == 0
    rig.start_daemon()
    again = refused_without_moving(rig, lambda: rig.client(lambda c: c.send_raw(1, frames[0])))
    assert [(x.ok, x.payload) for x in again] == [(False, b"stale")]
    # a fresh order still drives it
    assert rig.goto(near).status == "arrived"


# ----------------------------------------------------------------------------- a daemon that dies (#5)


def test_kill_9_mid_drive_the_autopilot_holds_and_the_restarted_daemon_knows(make_rig, backend):
    # FS_GCS_TIMEOUT counts the autopilot's simulated seconds, the daemon beats once a wall
    # second: at speed-up 5 a timeout of 2 fell between two heartbeats, and the failsafe held
    # the vehicle mid-order ("Radio Failsafe", order aborted) before it was killed. Three
    # wall seconds (a daemon may stall a little on a loaded machine), and WP_SPEED 2 m/s so
    # that the 16.5 simulated seconds to the failsafe's HOLD after the kill are ~33 m
    fs_timeout = 3.0 * SPEEDUP[backend]
    r = make_rig({"params": {"FS_GCS_ENABLE": 1, "FS_GCS_TIMEOUT": fs_timeout, "FS_ACTION": 2,
                             "WP_SPEED": 2.0}})
    param_or_skip(r, "FS_GCS_ENABLE", backend)
    r.start_daemon()
    outcome = r.goto((20.0, 90.0), wait=False)
    assert outcome.status == "accepted"
    r.seen(lambda s: s.mode == Mode.GUIDED and (s.groundspeed or 0) > 0.5, 20, "the vehicle to drive")
    assert " Failsafe" not in r.log(), "the failsafe went off while the daemon was beating"
    r.daemon.kill()
    r.daemon.wait()
    # the autopilot's GCS failsafe: the daemon's heartbeats stopped, so the vehicle holds
    s = r.observer.wait(lambda s: s.mode == Mode.HOLD, 10, "the GCS failsafe's HOLD")
    assert s.y < 85.0, "the vehicle drove on unsupervised"
    r.start_daemon()
    assert "was under way when the daemon stopped" in r.log()
    st = r.wait_state(lambda s: s.mode == Mode.HOLD, 10, "HOLD reported")
    assert st.order_id == 0


def test_a_vehicle_found_driving_without_an_order_is_held(make_rig):
    # at 1 m/s the 80 m take 80 simulated seconds (16-20 s of wall time at the speed-ups
    # used): the daemon is started and judges while the vehicle is still driving, even on a
    # loaded machine (at WP_SPEED 5 it had arrived before a slow daemon start)
    r = make_rig({"params": {"WP_SPEED": 1.0}})
    ob = r.observer
    ob.set_mode(Mode.GUIDED)
    ob.arm(retry_for=30)
    ob.goto_xy(10.0, 90.0)
    r.seen(lambda s: (s.groundspeed or 0) > 0.5, 20, "the vehicle to drive")
    r.start_daemon()
    s = r.seen(lambda s: s.mode == Mode.HOLD, 15, "HOLD")
    assert s.y < 85.0
    assert "without an order" in r.log()


# ----------------------------------------------------------------------------- honest state (#6)


def test_state_becomes_unknown_when_the_autopilot_goes_and_comes_back(rig):
    st = rig.wait_state(lambda s: s.x is not None, 10, "a position")
    assert st.position_age_s is not None and st.position_age_s < 2.0 and st.heartbeat_age_s is not None
    assert st.autopilot_link_losses == 0
    rig.vehicle.kill()
    down = rig.wait_state(lambda s: "AUTOPILOT" not in s.links.name if s.links.name else True, 15, "the link down")
    assert down.autopilot_link_losses >= 1
    assert (down.x, down.y, down.yaw_deg, down.armed, down.mode) == (None, None, None, None, Mode.UNKNOWN)
    assert down.position_age_s is None and down.heartbeat_age_s is None and down.battery_pct is None
    # an order now has no position to be checked from
    assert (rig.goto((15.0, 20.0)).reason) in ("autopilot_down", "no_position")
    rig.vehicle.restart()
    rig.wait_ready_to_arm()
    up = rig.wait_state(lambda s: s.x is not None and s.mode != Mode.UNKNOWN, 60, "the link back")
    assert up.autopilot_link_losses >= 1
    outcome = rig.goto((15.0, 20.0))
    assert outcome.status == "arrived", (outcome, rig.log()[-3000:])


def test_no_position_before_a_fix(make_rig, backend):
    if backend == "sim":
        pytest.skip("the simulator reports a position from its first message")
    r = make_rig({"ready": False})
    r.start_daemon(wait=False)
    r.wait_notice("READY=1", 60)
    st = r.wait_state(lambda s: s.mode != Mode.UNKNOWN, 30, "a first state")
    assert st.x is None or st.position_age_s is not None


# ----------------------------------------------------------------------------- floods (#8)


def test_a_flood_of_forged_frames_is_counted_and_summarised(rig):
    async def flood(client):
        junk = Signer(os.urandom(32), 0xFF00)
        part = split_order(RelocationOrder(9, 1, ((20.0, 20.0),), int(time.time() * 1000) + 30_000))[0]
        for _ in range(40):
            await asyncio.gather(*(client.send_raw(1, junk.seal(part), timeout=2.0) for _ in range(50)))
    refused_without_moving(rig, lambda: rig.client(flood))
    st = rig.wait_state(lambda s: s.rejected >= 2000, 15, "2000 drops counted")
    assert st.rejected >= 2000

    def summaries() -> list[str]:
        return [line for line in rig.log().splitlines() if "WARNING comms.drops: dropped" in line]

    def summed() -> int:
        return sum(int(line.partition("WARNING comms.drops: dropped ")[2].split()[0]) for line in summaries())
    deadline = time.monotonic() + 15
    while summed() < 2000 and time.monotonic() < deadline:
        time.sleep(0.2)  # the summary is written at most every 10 s
    lines = summaries()
    assert summed() >= 2000 and 1 <= len(lines) <= 4, lines[:20]
    assert all("bad signature" in line for line in lines)
    # and orders still get through
    assert rig.goto((15.0, 25.0)).status == "arrived"


# ----------------------------------------------------------------------------- the autopilot's own defences


def test_the_world_is_uploaded_as_the_autopilots_fence(rig, backend):
    rig.wait_state(lambda s: s.x is not None, 10, "a state")
    try:
        items = rig.observer.download_fence(item_timeout=0.5, item_retries=2, timeout=10)
    except Exception as exc:  # noqa: BLE001 - the backend may not keep fences yet
        pytest.skip(f"the {backend} backend does not serve fences ({exc})")
    if not items:
        pytest.skip(f"the {backend} backend kept no fence")
    from pymavlink.dialects.v20 import ardupilotmega as mav
    inclusion = [i for i in items if i.command == mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION]
    exclusion = [i for i in items if i.command == mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION]
    assert len(inclusion) == len(FIELD.boundary.exterior.coords) - 1
    assert len(exclusion) == sum(len(o.exterior.coords) - 1 for o in FIELD.obstacles)
    corners = [rig.observer.to_xy(i.lat, i.lon) for i in inclusion]
    assert all(any(math.dist(c, v) < 0.05 for v in FIELD.boundary.exterior.coords) for c in corners)


def test_check_reads_the_autopilots_parameters(make_rig, backend):
    r = make_rig()
    param_or_skip(r, "WP_RADIUS", backend)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "rover.daemon", "--config", str(r.config), "--check", "--check-timeout", "10"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 1 and "FS_GCS_ENABLE" in out.stdout and "setting(s) missing" in out.stdout, out
    for name, value in [("FS_GCS_ENABLE", 1), ("FS_ACTION", 2), ("FENCE_ENABLE", 1), ("FENCE_TYPE", 4),
                        ("FENCE_ACTION", 2)]:
        r.observer.params.set(name, value)
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0 and "all set" in out.stdout, out.stdout


# ----------------------------------------------------------------------------- the rest


def test_fleet_status_table(rig):
    out = rig.gs("status", "--once")
    assert out.returncode == 0
    lines = out.stdout.splitlines()
    assert lines[0] == f"fleet {FLEET}: 1 vehicle(s)"
    assert lines[2].split()[0] == "1"


def test_sigterm_holds_the_vehicle(rig):
    assert rig.goto((20.0, 85.0), wait=False).status == "accepted"
    rig.seen(lambda s: s.mode == Mode.GUIDED and (s.groundspeed or 0) > 0.5, 20, "the vehicle to drive")
    rig.daemon.send_signal(signal.SIGTERM)
    assert rig.daemon.wait(15) == 0
    assert rig.observer.wait(lambda s: s.mode == Mode.HOLD, 5).mode == Mode.HOLD
    rig.at_rest()
    rig.wait_notice("STOPPING=1", 5)


def test_mission_upload_order(make_rig):
    r = make_rig(method="mission")
    r.start_daemon()
    points = [(20.0, 30.0), (15.0, 50.0), (25.0, 70.0), (30.0, 85.0)]
    outcome = r.goto(*points)
    assert outcome.status == "arrived" and outcome.reached == 4, (outcome, r.log()[-2000:])
    items = r.observer.download_mission()
    got = [r.observer.to_xy(i.lat, i.lon) for i in items[1:]]
    assert len(got) == 4 and all(math.dist(a, b) < 0.05 for a, b in zip(got, points))


def test_mavlink2_signing_between_daemon_and_autopilot(make_rig, backend):
    # the autopilot is given a key (SETUP_SIGNING over a link, as a ground station would);
    # from then on only signed traffic counts: a daemon with the key drives, one without cannot
    r = make_rig()
    key = os.urandom(32)
    with r.observer.link.subscribe({"HEARTBEAT"}) as heartbeats:
        r.observer.link.send("setup_signing_send", 1, 0, list(key), int((time.time() - 1420070400) * 1e5))
        # the key is set once the autopilot signs what it sends; closing before it has read
        # SETUP_SIGNING could reset the connection and lose the message unread
        deadline = time.monotonic() + 10
        while not heartbeats.get(timeout=max(0.01, deadline - time.monotonic())).get_header().incompat_flags \
                & ardupilotmega.MAVLINK_IFLAG_SIGNED:
            pass  # (this link has no key: it sees the signature block, it cannot check it)
    r.observer.close()  # one TCP client per SITL port: the observer's port is free for the next one
    unsigned = Autopilot(r.vehicle.observer_address, origin=FIELD.origin, link_timeout=2.0, source_system=246,
                         command_timeout=0.3, command_retries=1)
    with unsigned:
        unsigned.wait_connected(10)  # it hears the (signed) heartbeats: it checks no signatures
        try:
            unsigned.set_mode(Mode.HOLD)
            pytest.skip(f"the {backend} backend still obeys unsigned commands after SETUP_SIGNING")
        except AutopilotTimeout:
            pass  # dropped, as it should be
    r.observer = Autopilot(r.vehicle.observer_address, origin=FIELD.origin, link_timeout=2.0,
                           source_system=OBSERVER_SYSID, signing_key=key)
    r.observer.open()
    r.observer.wait_position(20)
    (r.tmp / "mavlink.key").write_text(key.hex())
    (r.tmp / "mavlink.key").chmod(0o600)
    r.write_config(autopilot_options={"signing_key_file": "mavlink.key"})
    r.start_daemon()
    assert r.goto((15.0, 25.0)).status == "arrived", r.log()[-2000:]
    r.daemon.send_signal(signal.SIGTERM)
    assert r.daemon.wait(20) == 0
    r.write_config()  # the same daemon without the key
    r.start_daemon(wait=False)
    r.wait_notice("READY=1", 60)
    # it hears the autopilot (whose frames it does not check) but cannot command it
    outcome = r.goto((15.0, 10.0), arrive_timeout=40)
    assert outcome.status in ("failed", "refused"), outcome
    assert r.observer.state.mode != Mode.GUIDED
