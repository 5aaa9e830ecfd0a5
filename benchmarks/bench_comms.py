"""Order-to-ack latency and state-message rate over Zenoh on loopback with 10 rovers.

Ten `rover.daemon.RoverDaemon`s, each with its own Zenoh session listening on 127.0.0.1,
and one ground-station `comms.fleet.FleetClient` connected to all of them, all in this
process. A rover's autopilot is a stand-in that accepts every command at once, so the
figures are those of the messaging path: seal → Zenoh query → verify (and the replay memory
written to the state directory) → reassemble → world check in the grown world → journal →
signed ack → verify. The ack comes before arming, so the autopilot is not on this path. The reference is a bare Zenoh query on the same
sessions to a queryable that echoes its payload, with no codec or signing.

Target: p95 order-to-ack ≤ 50 ms.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import socket
import statistics
import tempfile
import time

from comms.fleet import FleetClient
from comms.messages import Link
from comms.transport import FleetKeys, Reply
from comms.zenoh_transport import ZenohSettings, ZenohTransport
from planning.loaders import load_world
from comms.messages import Mode as ApMode
from rover.autopilot import Telemetry
from rover.config import parse_config
from rover.daemon import RoverDaemon

ROVERS = 10
FLEET = "bench"
KEY = bytes(range(32))


class InstantAutopilot:
    """Accepts every command at once; the vehicle teleports to each target. Its telemetry is
    always fresh (ages of zero) and arrives as one snapshot per change."""

    class _Params:
        def get_many(self, names, **_):
            return {n: {"WP_RADIUS": 2.0, "WP_SPEED": 2.0}.get(n) for n in names}

    class _Ticket:
        cancelled = False

        def cancel(self) -> None:
            self.cancelled = True

    def __init__(self, x: float, y: float) -> None:
        self._state = Telemetry(connected=True, system_id=1, mode=ApMode.HOLD, armed=False, lat=0.0, lon=0.0,
                                x=x, y=y, yaw_deg=0.0, battery_remaining=90, battery_voltage=12.4)
        self.params = self._Params()
        self._changed: asyncio.Event | None = None

    @property
    def state(self) -> Telemetry:
        now = time.monotonic()
        return dataclasses.replace(self._state, last_heartbeat=now, position_time=now)

    def _set(self, **changes) -> None:
        self._state = dataclasses.replace(self._state, **changes)

    async def telemetry(self):
        while True:
            yield self.state
            await asyncio.sleep(0.1)

    async def wait_async(self, predicate, timeout, what=""):
        return self.state

    def ticket(self):
        return self._Ticket()

    def upload_fence_world(self, world, **_) -> int:
        return 0

    def set_mode(self, mode, **_) -> None:
        self._set(mode=int(mode))

    def arm(self, **_) -> None:
        self._set(armed=True)

    def goto_xy(self, x: float, y: float, **_) -> None:
        self._set(mode=ApMode.GUIDED, x=x, y=y)

    def hold(self) -> None:
        self.set_mode(ApMode.HOLD)

    def close(self) -> None:
        pass


#: lock files of the ports this process holds (kept open until it exits)
_HELD: list = []


def _port() -> int:
    """A loopback port nothing can take between picking it and the daemon's bind.

    Ports the kernel hands out by itself (bind to 0, outgoing connections) come from the
    ephemeral range, so the pick is made below it; and a lock file held for the life of this
    process keeps any other process that picks this way off the same port.
    """
    import fcntl
    import os
    import random
    import tempfile

    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            low = int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        low = 32768
    rng = random.Random()
    for _ in range(1000):
        port = rng.randrange(max(1024, low - 12000), low)
        lock = open(os.path.join(tempfile.gettempdir(), f"sightlink-port-{port}.lock"), "w")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            lock.close()
            continue
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))  # free now; only an explicit bind elsewhere could take it
            except OSError:
                lock.close()
                continue
        _HELD.append(lock)
        return port
    raise RuntimeError("no free loopback port below the ephemeral range")


def _percentile(values: list[float], q: float) -> float:
    values = sorted(values)
    return values[min(len(values) - 1, int(round(q * (len(values) - 1))))]


async def _run(quick: bool) -> dict:
    world = load_world("field")
    ports = [_port() for _ in range(ROVERS)]
    stop = asyncio.Event()
    daemons, tasks = [], []
    state_root = tempfile.TemporaryDirectory(prefix="bench-comms-")
    for i, port in enumerate(ports):
        config = parse_config({
            "vehicle_id": i + 1, "fleet": FLEET, "world": "field", "state_rate_hz": 10,
            "state_directory": f"{state_root.name}/rover{i + 1}",
            "security": {"key_hex": KEY.hex()}, "autopilot": {"address": "tcp:127.0.0.1:9"},
            "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]},
            "orders": {"hold_on_arrival": False},
        })
        ap = InstantAutopilot(10.0 + i, 10.0)
        d = RoverDaemon(config, world, ap, ZenohTransport(config.zenoh))  # type: ignore[arg-type]
        daemons.append(d)
        tasks.append(asyncio.create_task(d.run(stop)))

    gs = ZenohTransport(ZenohSettings(connect=tuple(f"tcp/127.0.0.1:{p}" for p in ports)))
    await gs.open()
    client = FleetClient(gs, FleetKeys(FLEET), KEY)
    keys = FleetKeys(FLEET)

    # reference queryables on every rover's session
    async def echo(key: str, payload: bytes) -> Reply:
        return Reply(payload)
    for i, d in enumerate(daemons):
        d.transport.serve(f"{keys.prefix}/bench/{i + 1}", echo)

    # wait until the ground station hears every rover
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        states = await client.collect_states(0.3)
        if len(states) == ROVERS and all(Link.ZENOH in s.links for s in states.values()):
            break

    n_orders = 20 if quick else 100
    ack_ms: list[float] = []
    ref_ms: list[float] = []
    payload = bytes(64)
    for k in range(n_orders):
        vid = k % ROVERS + 1
        goal = (10.0 + (vid - 1), 12.0 + (k // ROVERS) % 2 * 2.0)  # alternate between two free points
        t0 = time.perf_counter()
        outcome = await client.send_order(vid, [goal], wait=False)
        ack_ms.append((time.perf_counter() - t0) * 1000)
        assert outcome.status == "accepted", outcome
        t0 = time.perf_counter()
        replies = await gs.request(f"{keys.prefix}/bench/{vid}", payload, timeout=2.0)
        ref_ms.append((time.perf_counter() - t0) * 1000)
        assert replies and replies[0].payload == payload

    # state rate: what the ground station receives from 10 rovers at 10 Hz each
    window = 2.0 if quick else 5.0
    received = 0

    def count(_state) -> None:
        nonlocal received
        received += 1
    await client.collect_states(window, count)
    state_rate = received / window

    # raw reference: the same sessions, bare 65-byte puts at the same rate, no signing
    raw = 0

    def raw_count(key: str, data: bytes) -> None:
        nonlocal raw
        raw += 1
    sub = gs.subscribe(f"{keys.prefix}/raw/*", raw_count)
    await asyncio.sleep(0.3)
    t_end = time.monotonic() + window
    period = 1.0 / 10
    while time.monotonic() < t_end:
        for i, d in enumerate(daemons):
            await d.transport.publish(f"{keys.prefix}/raw/{i + 1}", bytes(65))
        await asyncio.sleep(period)
    await asyncio.sleep(0.2)
    sub.close()
    raw_rate = raw / window

    # saturation: one rover seals and publishes states back to back; the GS verifies them
    burst = 0.5 if quick else 2.0
    signed = raw_fast = 0
    sender = daemons[0]

    def signed_count(_state) -> None:
        nonlocal signed
        signed += 1
    collector = asyncio.create_task(client.collect_states(burst + 0.5, signed_count))
    await asyncio.sleep(0.2)
    sent = 0
    t_end = time.monotonic() + burst
    while time.monotonic() < t_end:
        for _ in range(50):
            await sender.transport.publish(keys.state(1), sender.state_signer.seal(sender.state()))
            sent += 1
        await asyncio.sleep(0)
    await collector
    signed_rate = min(signed, sent) / burst

    def raw_fast_count(key: str, data: bytes) -> None:
        nonlocal raw_fast
        raw_fast += 1
    sub = gs.subscribe(f"{keys.prefix}/raw/*", raw_fast_count)
    await asyncio.sleep(0.3)
    frame = bytes(65)
    sent_raw = 0
    t_end = time.monotonic() + burst
    while time.monotonic() < t_end:
        for _ in range(50):
            await sender.transport.publish(f"{keys.prefix}/raw/1", frame)
            sent_raw += 1
        await asyncio.sleep(0)
    await asyncio.sleep(0.5)
    sub.close()
    raw_fast_rate = min(raw_fast, sent_raw) / burst

    stop.set()
    await asyncio.gather(*tasks, return_exceptions=True)
    await gs.close()
    with contextlib.suppress(OSError):
        state_root.cleanup()
    return {
        "orders": n_orders, "ack_p50_ms": statistics.median(ack_ms), "ack_p95_ms": _percentile(ack_ms, 0.95),
        "ref_p50_ms": statistics.median(ref_ms), "ref_p95_ms": _percentile(ref_ms, 0.95),
        "state_rate_per_s": state_rate, "state_rate_expected": ROVERS * 10.0, "raw_rate_per_s": raw_rate,
        "max_signed_per_s": signed_rate, "max_raw_per_s": raw_fast_rate,
    }


def main(quick: bool = False) -> dict:
    import logging
    logging.getLogger("rover").setLevel(logging.ERROR)  # the bench's rovers hold the master key on purpose
    r = asyncio.run(_run(quick))
    print(f"comms: {ROVERS} rovers on Zenoh loopback, {r['orders']} orders")
    print(f"  order-to-ack   p50 {r['ack_p50_ms']:.2f} ms  p95 {r['ack_p95_ms']:.2f} ms  (target p95 <= 50 ms: "
          f"{'met' if r['ack_p95_ms'] <= 50 else 'MISSED'})")
    print(f"  reference (bare zenoh query echo)  p50 {r['ref_p50_ms']:.2f} ms  p95 {r['ref_p95_ms']:.2f} ms")
    print(f"  ratio ack/reference  p50 {r['ack_p50_ms'] / r['ref_p50_ms']:.1f}x  "
          f"p95 {r['ack_p95_ms'] / r['ref_p95_ms']:.1f}x")
    print(f"  state messages at the ground station: {r['state_rate_per_s']:.1f}/s "
          f"(10 rovers x 10 Hz = {r['state_rate_expected']:.0f}/s); bare puts at the same rate "
          f"{r['raw_rate_per_s']:.1f}/s; ratio {r['state_rate_per_s'] / max(r['raw_rate_per_s'], 1e-9):.2f}")
    print(f"  saturation, one rover back to back: {r['max_signed_per_s']:.0f} signed states/s verified at the "
          f"ground station vs {r['max_raw_per_s']:.0f} bare puts/s; ratio "
          f"{r['max_signed_per_s'] / max(r['max_raw_per_s'], 1e-9):.2f}")
    return r


if __name__ == "__main__":
    import sys
    main(quick="--quick" in sys.argv)
