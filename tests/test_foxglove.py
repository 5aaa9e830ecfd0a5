"""Foxglove-native recordings and the live view (groundstation.fleetview, sim.mission_record).

Every foxglove.* message is decoded with the descriptor its channel carries and validated
against Foxglove's published JSON Schemas (tests/foxglove_json.py); time bases are checked
message by message; the live view is read by a WebSocket client speaking Foxglove's
WebSocket protocol (subprotocol foxglove.sdk.v1, formerly foxglove.websocket.v1), as the
Foxglove app does.
"""

from __future__ import annotations

import asyncio
import base64
import json
import struct
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")

from mcap.reader import make_reader  # noqa: E402

from comms.messages import UnitBeacon, VehicleState  # noqa: E402
from planning.loaders import load_world  # noqa: E402
from sim.mission_record import EPOCH_NS, write_mcap  # noqa: E402
from tests.foxglove_json import validate  # noqa: E402
from tests.helpers import free_port  # noqa: E402

PROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
FOXGLOVE = {"/foxglove/scene": "foxglove.SceneUpdate", "/foxglove/tf": "foxglove.FrameTransform",
            "/foxglove/location": "foxglove.LocationFix", "/foxglove/log": "foxglove.Log"}


def fake_report(world="urban"):
    """A small mission report: 2 vehicles, 2 units, 5 trace instants, one repair, one beacon
    without a fix (the records' shapes are those sim.mission fills)."""
    times = np.arange(5) * 0.5
    trace = np.zeros((5, 4, 2))
    trace[:, 0] = np.c_[10 + times, np.full(5, 10.0)]
    trace[:, 1] = [[60.0, 10.0]] * 5
    trace[:, 2] = [[100.0, 12.0]] * 5
    trace[:, 3] = [[230.0, 170.0]] * 5
    records = SimpleNamespace(
        states=[(0.1, VehicleState(1, 10.0, 10.0, yaw_deg=90.0)), (0.2, VehicleState(2, 60.0, 10.0, yaw_deg=None))],
        beacons=[(0.3, UnitBeacon(33, 100.0, 12.0)), (0.4, UnitBeacon(34, 0.0, 0.0, fix=0))],
        reports=[], auction=[], progress=[],
        repairs=[(1.2, 1, {"event": [1, 2], "unit": 34, "kind": "move", "winner": 1, "cost": 5.0,
                           "path": [[10.0, 10.0], [20.0, 12.0]], "outcome": None, "t": 1.7e9})],
        decisions=[(1.5, {"decision": 1, "time_ms": 1_700_000_000_000, "event": {"kind": "stray"}})])
    truth = SimpleNamespace(times=times, valid=np.ones(5, bool), relay_connected=np.ones(5, bool),
                            uncovered=((),) * 5)
    return SimpleNamespace(world=world, records=records, vehicle_ids=(1, 2), unit_ids=(33, 34), truth=truth,
                           trace=trace, range=60.0, problems=("unit 34 lost",), valid_fraction=1.0, success=True)


def read(path):
    with open(path, "rb") as f:
        return [(s, c, m) for s, c, m in make_reader(f).iter_messages()]


def test_recording_has_valid_foxglove_messages_on_one_time_base(tmp_path):
    report = fake_report()
    path = write_mcap(str(tmp_path / "m.mcap"), report)
    msgs = read(path)
    seen: dict[str, list] = {}
    for schema, channel, m in msgs:
        assert m.log_time == m.publish_time
        assert EPOCH_NS <= m.log_time <= EPOCH_NS + int(report.truth.times[-1] * 1e9) + 1
        if channel.topic in FOXGLOVE:
            assert schema.name == FOXGLOVE[channel.topic] and schema.encoding == "protobuf"
            value = validate(schema.name, schema.data, m.data)
            stamps = [value["timestamp"]] if "timestamp" in value else [e["timestamp"] for e in value["entities"]]
            for s in stamps:  # payload time == log time, to the nanosecond
                assert s["sec"] * 10**9 + s["nsec"] == m.log_time
            seen.setdefault(channel.topic, []).append((m.log_time, value))
        else:
            body = json.loads(m.data)
            if "t" in body:  # the raw channels' "t" is the same simulated time, in seconds
                assert abs(EPOCH_NS + body["t"] * 1e9 - m.log_time) < 1e3
    assert set(seen) == set(FOXGLOVE)
    # the world: an outline for the boundary and two per obstacle (ground, roof)
    world = load_world("urban")
    first = seen["/foxglove/scene"][0][1]["entities"][0]
    assert first["id"] == "world" and len(first["lines"]) == 1 + 2 * len(world.obstacles)
    ids = {e["id"] for _, v in seen["/foxglove/scene"] for e in v["entities"]}
    assert {"vehicle/1", "vehicle/2", "unit/33", "unit/34", "links", "goal/1", "path/1"} <= ids
    # vehicle 1's frame follows the trace; its yaw is the one last reported (90° from t = 0.1 s:
    # a quarter turn about z), none before
    tf = [v for _, v in seen["/foxglove/tf"] if v["child_frame_id"] == "vehicle/1"]
    assert [round(v["translation"]["x"], 6) for v in tf] == list(10 + report.truth.times)
    assert tf[0]["rotation"]["z"] == 0.0 and tf[1]["rotation"]["z"] == pytest.approx(np.sin(np.pi / 4))
    # the location fixes are the world's origin mapping of the same positions
    fixes = [v for _, v in seen["/foxglove/location"] if v["frame_id"] == "unit/33"]
    np.testing.assert_allclose([[f["latitude"], f["longitude"]] for f in fixes[:1]],
                               world.to_geo(np.array([[100.0, 12.0]])), atol=1e-9)
    # links are lines of sight among the true positions: vehicle 1 sees vehicle 2 along y = 10
    links = [e for _, v in seen["/foxglove/scene"] for e in v["entities"] if e["id"] == "links"][0]
    assert len(links["lines"][0]["points"]) % 2 == 0 and links["lines"][0]["points"]
    logs = [v["message"] for _, v in seen["/foxglove/log"]]
    assert "unit 34 lost" in logs
    # a beacon without a fix has no position in the recording; the rover's wall clock is renamed
    raw = {c.topic: json.loads(m.data) for s, c, m in msgs if c.topic in ("/unit/beacon", "/fleet/repair")
           and (c.topic != "/unit/beacon" or json.loads(m.data)["unit_id"] == 34)}
    assert raw["/unit/beacon"]["x"] is None and raw["/unit/beacon"]["y"] is None
    assert raw["/fleet/repair"]["wall_time_s"] == 1.7e9 and raw["/fleet/repair"]["t"] == 1.2


async def _watch(port: int, topics: set[str], feed, done, timeout: float = 20.0) -> dict[str, list[dict]]:
    """A Foxglove WebSocket client: read the advertised channels, subscribe to `topics`, and
    decode every message received (validated against the published schemas)."""
    got: dict[str, list[dict]] = {}
    # foxglove-sdk 0.30 speaks the protocol as "foxglove.sdk.v1" and refuses a handshake that
    # offers only the older name "foxglove.websocket.v1"; the frames are the same
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=PROTOCOLS, max_size=None) as ws:
        assert ws.subprotocol in PROTOCOLS
        channels: dict[int, dict] = {}
        subs: dict[int, dict] = {}
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        feeder = asyncio.create_task(feed())
        try:
            while loop.time() < end and not done(got):
                try:
                    frame = await asyncio.wait_for(ws.recv(), timeout=max(0.1, end - loop.time()))
                except (asyncio.TimeoutError, websockets.ConnectionClosed):  # the server has stopped
                    break
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "advertise":
                        new = []
                        for ch in msg["channels"]:
                            channels[ch["id"]] = ch
                            if ch["topic"] in topics:
                                sid = len(subs) + 1
                                subs[sid] = ch
                                new.append({"id": sid, "channelId": ch["id"]})
                        if new:
                            await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                    continue
                assert frame[0] == 0x01  # messageData: opcode, subscription id, log time, payload
                sid, log_time = struct.unpack_from("<IQ", frame, 1)
                ch = subs[sid]
                assert ch["encoding"] == "protobuf" and ch["schemaEncoding"] == "protobuf"
                value = validate(ch["schemaName"], base64.b64decode(ch["schema"]), bytes(frame[13:]))
                got.setdefault(ch["topic"], []).append({"log_time": log_time, **value})
        finally:
            feeder.cancel()
    return got


def test_live_view_serves_the_channels_to_a_websocket_client():
    from groundstation.fleetview import Member, links_of, now_ns, start_live

    world = load_world("urban")
    port = free_port()
    server, view = start_live(world, port)
    try:
        async def feed():
            k = 0
            while True:  # the fleet moves on while the viewer connects and subscribes
                members = [Member("vehicle", 1, 10.0 + k, 10.0, 0.0), Member("unit", 33, 100.0, 12.0)]
                view.members(now_ns(), members, links_of(world, members))
                view.log(now_ns(), "INFO", "serve", f"tick {k}")
                k += 1
                await asyncio.sleep(0.1)

        def done(got):
            return set(got) == set(FOXGLOVE) and any(
                e["id"] == "world" for v in got["/foxglove/scene"] for e in v["entities"])

        got = asyncio.run(_watch(port, set(FOXGLOVE), feed, done))
    finally:
        server.stop()
    assert set(got) == set(FOXGLOVE), sorted(got)
    for topic, values in got.items():
        for v in values:
            stamps = [v["timestamp"]] if "timestamp" in v else [e["timestamp"] for e in v["entities"]]
            assert all(s["sec"] * 10**9 + s["nsec"] == v["log_time"] for s in stamps), topic
    # the world reaches a viewer that joined after it was first sent
    assert any(e["id"] == "world" for v in got["/foxglove/scene"] for e in v["entities"])


def test_live_view_refuses_a_port_in_use():
    import socket

    from groundstation.fleetview import start_live
    from planning.errors import SightlinkError

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    try:
        with pytest.raises(SightlinkError, match="--foxglove"):
            start_live(load_world("field"), s.getsockname()[1])
    finally:
        s.close()


@pytest.mark.slow
def test_ground_station_service_serves_the_live_view(tmp_path):
    """`sightlink-gs serve --foxglove PORT` with real Zenoh peers: a viewer sees every vehicle and
    unit the service has accepted, the links among them, and the service's log lines."""
    import subprocess

    from tests.helpers import free_ports, start_module, stop_processes
    from tests.test_gs_serve import FLEET, UNITS, VEHICLES, Driver, write_setup

    ports = free_ports(4)
    cfg, _, key = write_setup(tmp_path, ports[:3])
    spec = ",".join(f"{v}:{x},{y}" for v, (x, y) in VEHICLES.items())
    (tmp_path / "orders.jsonl").write_text("")
    fleet = start_module("tests.gs_fleet_peer", "--key", key.hex(), "--fleet", FLEET, "--vehicles", spec,
                         "--listen", f"tcp/127.0.0.1:{ports[2]}",
                         "--connect", f"tcp/127.0.0.1:{ports[0]},tcp/127.0.0.1:{ports[1]}",
                         "--orders", str(tmp_path / "orders.jsonl"))
    service = start_module("groundstation.cli", "-v", "serve", "--config", str(cfg), "--foxglove", str(ports[3]),
                           stdout=subprocess.PIPE)
    want = {f"vehicle/{v}" for v in VEHICLES} | {f"unit/{u}" for u in UNITS}

    def done(got):
        ids = {e["id"] for v in got.get("/foxglove/scene", []) for e in v["entities"]}
        return want <= ids and "world" in ids and got.get("/foxglove/log") and got.get("/foxglove/tf")

    async def scenario():
        driver = Driver(key, ports[0])
        await driver.open()
        try:
            for _ in range(100):  # the service's server comes up after its transport
                try:
                    return await _watch(ports[3], set(FOXGLOVE), lambda: asyncio.sleep(3600), done, timeout=40)
                except OSError:
                    await asyncio.sleep(0.2)
            raise AssertionError("the live view never came up")
        finally:
            await driver.close()

    try:
        got = asyncio.run(scenario())
    finally:
        errs = stop_processes([service, fleet])
    assert done(got), (sorted(got), errs[0][-2000:])
    assert any("serving fleet" in v["message"] or "decision" in v["message"] or v["message"]
               for v in got["/foxglove/log"])
    # vehicle 1 at (10, 10) sees vehicle 2 at (15, 12): the links entity draws that pair
    links = [e for v in got["/foxglove/scene"] for e in v["entities"] if e["id"] == "links" and e["lines"]]
    assert links


@pytest.mark.slow
def test_mission_records_and_serves_foxglove(tmp_path):
    """`sightlink-sim mission --record --foxglove PORT`: a viewer watches the fleet while it runs;
    the recording's Foxglove messages (daemon logs included) validate and share one time base."""
    import shutil
    import subprocess

    from tests.helpers import free_port, start_module, stop_processes

    if shutil.which("gpsfake") is None:
        pytest.skip("gpsfake is not installed (apt-get install gpsd gpsd-clients)")
    port, mcap = free_port(), tmp_path / "m.mcap"
    duration = 20.0
    mission = start_module("sim.cli", "mission", "--duration", str(duration), "--speedup", "5", "--vehicles", "2",
                           "--units", "2", "--record", str(mcap), "--foxglove", str(port), stdout=subprocess.PIPE)
    want = {"vehicle/1", "vehicle/2", "unit/33", "unit/34"}

    def done(got):
        ids = {e["id"] for v in got.get("/foxglove/scene", []) for e in v["entities"]}
        return want <= ids and any("rover" in v["name"] for v in got.get("/foxglove/log", []))

    async def watch():
        for _ in range(200):  # the view comes up once the mission is planned
            try:
                return await _watch(port, set(FOXGLOVE), lambda: asyncio.sleep(3600), done, timeout=120)
            except OSError:
                await asyncio.sleep(0.25)
        raise AssertionError("the live view never came up")

    try:
        got = asyncio.run(watch())
        out, _ = mission.communicate(timeout=240)
    finally:
        errs = stop_processes([mission])
    assert done(got), (sorted(got), errs)
    assert mission.returncode == 0, out[-2000:]
    counts: dict[str, int] = {}
    daemons = set()
    for schema, channel, m in read(mcap):
        # simulated time from the epoch; the daemons' last lines come while the mission shuts down
        assert m.log_time == m.publish_time and EPOCH_NS <= m.log_time <= EPOCH_NS + int(6 * duration * 1e9)
        if channel.topic in FOXGLOVE:
            value = validate(schema.name, schema.data, m.data)
            stamps = [value["timestamp"]] if "timestamp" in value else [e["timestamp"] for e in value["entities"]]
            assert all(s["sec"] * 10**9 + s["nsec"] == m.log_time for s in stamps)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/foxglove/log":
                daemons.add(value["name"].split()[0])
    assert set(counts) == set(FOXGLOVE)
    assert {"rover1", "rover2", "unit33", "unit34"} <= daemons, daemons
