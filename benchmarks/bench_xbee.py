"""Request/reply round trip and broadcast throughput over XBee, through the emulator at 250 kbit/s.

Two emulated modules (`sim.radio`, no loss, 2 ms latency, one shared channel at 250 kbit/s),
each opened by an `XBeeTransport` (digi-xbee on a pseudo-terminal), in this process.

- Round trip: `request` of a 64-byte payload (an order part's size) to a handler that echoes it.
  Reference: the same exchange done with digi-xbee's own blocking API (`send_data_64` there and
  back from the data callback), on the same modules. The floor is the radio's: two unicast air
  times plus twice the latency.
- Throughput: largest signed frames (118 bytes, two fragments at NP 73) broadcast as fast as
  the transport's window allows, counted at the receiver. Reference: the channel's capacity,
  one frame per the air time of its fragments.
- Frame sizes: every message kind's largest signed frame, its radio payload, the packets it
  takes at NP 73 and its air time, against the earlier 12-byte-tag layout.
- Ten rovers: ten transports on one channel, each broadcasting its signed state at 2 Hz (the
  daemon's default) for a few seconds; delivered states per second at one listener, and the
  share of the channel the states take. Reference: the offered load.
"""

from __future__ import annotations

import asyncio
import statistics
import threading
import time

from common import row

from comms import codec
from comms.auth import Signer
from comms.messages import (
    AuctionAward, AuctionBid, AuctionCall, AwardKind, Mode, OrderPart, UnitBeacon, ValidityReport, VehicleState,
)
from comms.transport import FleetKeys, Reply
from comms.xbee_transport import PUBLISH_HEADER, XBeeConfig, XBeeTransport, air_time, fragment
from sim.radio import RadioConfig, RadioThread

KEYS = FleetKeys("bench")
LATENCY_S = 0.002


def _raw_round_trips(radio: RadioThread, n: int) -> list[float]:
    """Round trips with digi-xbee's blocking calls alone (no transport)."""
    from digi.xbee.devices import DigiMeshDevice
    from digi.xbee.models.address import XBee64BitAddress

    a, b = DigiMeshDevice(radio.ports[0], 115200), DigiMeshDevice(radio.ports[1], 115200)
    a.open()
    b.open()
    back = XBee64BitAddress.from_hex_string(radio.addresses[0])
    got = threading.Event()

    def echo(message) -> None:
        threading.Thread(target=b.send_data_64, args=(back, message.data)).start()

    b.add_data_received_callback(echo)
    a.add_data_received_callback(lambda message: got.set())
    to_b = XBee64BitAddress.from_hex_string(radio.addresses[1])
    times = []
    try:
        for _ in range(n):
            got.clear()
            t0 = time.perf_counter()
            a.send_data_64(to_b, bytes(68))
            got.wait(2.0)
            times.append(time.perf_counter() - t0)
    finally:
        a.close()
        b.close()
    return times


async def _transport_figures(radio: RadioThread, n: int, burst: int) -> tuple[list[float], float, float]:
    a = XBeeTransport(XBeeConfig(port=radio.ports[0]), KEYS)
    b = XBeeTransport(XBeeConfig(port=radio.ports[1]), KEYS)
    await a.open()
    await b.open()

    async def echo(key: str, payload: bytes) -> Reply:
        return Reply(payload)

    b.serve(KEYS.order(2), echo)
    await b.publish(KEYS.state(2), b"")  # a learns b's address
    await asyncio.sleep(0.2)
    rtts = []
    for _ in range(n):
        t0 = time.perf_counter()
        replies = await a.request(KEYS.order(2), bytes(64), timeout=2.0)
        rtts.append(time.perf_counter() - t0)
        assert replies, "no reply"
    received = 0
    last = [0.0]

    def count(key: str, data: bytes) -> None:
        nonlocal received
        received += 1
        last[0] = time.perf_counter()

    b.subscribe(KEYS.beacon("*"), count)
    t0 = time.perf_counter()
    await asyncio.gather(*(a.publish(KEYS.beacon(1), bytes(codec.MAX_FRAME)) for _ in range(burst)))
    deadline = time.monotonic() + 5
    while received < burst and time.monotonic() < deadline:
        await asyncio.sleep(0.01)
    elapsed = last[0] - t0
    await a.close()
    await b.close()
    return rtts, received / elapsed, received / burst


NP = 73
OLD_TAG = 12


def _air(payload_len: int) -> float:
    """Air time of a broadcast payload, in its fragments at NP."""
    return sum(air_time(len(p)) for p in fragment(bytes(payload_len), NP, 0))


def _frame_sizes() -> None:
    signer = Signer(bytes(32), 1)
    largest = {
        "VehicleState": VehicleState(1, 1.0, 2.0, 3.0, Mode.GUIDED, seen_vehicles=(2, 3, 4), seen_units=(5, 6, 7)),
        "UnitBeacon": UnitBeacon(1, 1.0, 2.0, 1, 0.5, 3),
        "OrderPart": OrderPart(1, 2, 3, 0, 1, ((1.0, 2.0),) * codec.WAYPOINTS_PER_PART),
        "ValidityReport": ValidityReport(1, 2, 3, False, bytes(20), 4, 5, 6),
        "AuctionCall": AuctionCall(1, 2, 3, 4, 1500),
        "AuctionBid": AuctionBid(1, 2, 3, True, 10.0),
        "AuctionAward": AuctionAward(1, 2, 3, AwardKind.AWARDED, 2, 10.0, 100),
    }
    print(f"  {'message':<16} {'frame':>6} {'radio':>6} {'packets':>8} {'air ms':>7}   {'with a 12-byte tag':>18}")
    for name, message in largest.items():
        frame = len(signer.seal(message))
        radio = frame + PUBLISH_HEADER.size
        old = radio - codec.SIG_SIZE + OLD_TAG
        print(f"  {name:<16} {frame:>6} {radio:>6} {len(fragment(bytes(radio), NP, 0)):>8} {_air(radio) * 1000:>7.2f}"
              f"   {old:>6} B, {air_time(old) * 1000:.2f} ms   ratio {_air(radio) / air_time(old):.2f}x")


async def _ten_rovers(radio: RadioThread, seconds: float, rate_hz: float) -> tuple[float, float, float]:
    rovers = [XBeeTransport(XBeeConfig(port=radio.ports[k]), KEYS) for k in range(10)]
    listener = XBeeTransport(XBeeConfig(port=radio.ports[10]), KEYS)
    for t in (*rovers, listener):
        await t.open()
    heard = [0]
    listener.subscribe(KEYS.state("*"), lambda k, d: heard.__setitem__(0, heard[0] + 1))
    signers = [Signer(bytes(32), v + 1) for v in range(10)]

    async def rover(k: int) -> None:
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < seconds:
            state = VehicleState(k + 1, 10.0 * k, 5.0, 90.0, Mode.GUIDED, seen_vehicles=(1, 2), seen_units=(101,))
            await rovers[k].publish(KEYS.state(k + 1), signers[k].seal(state))
            n += 1
            await asyncio.sleep(max(0.0, t0 + n / rate_hz - time.monotonic()))

    t0 = time.monotonic()
    await asyncio.gather(*(rover(k) for k in range(10)))
    await asyncio.sleep(0.3)
    elapsed = time.monotonic() - t0
    air = sum(t.stats().air_time_s for t in rovers)
    for t in (*rovers, listener):
        await t.close()
    return heard[0] / elapsed, 10 * rate_hz, air / elapsed


def main(quick: bool = False) -> None:
    n, burst = (30, 200) if quick else (200, 1000)
    config = RadioConfig(modules=2, latency_s=LATENCY_S)
    with RadioThread(config) as radio:
        rtts, rate, delivered = asyncio.run(_transport_figures(radio, n, burst))
    with RadioThread(config) as radio:
        raw = _raw_round_trips(radio, n)
    floor = 2 * (air_time(68, unicast=True) + LATENCY_S)
    ours, ref = statistics.median(rtts) * 1000, statistics.median(raw) * 1000
    print(f"  radio floor for one round trip (2 x air time + latency): {floor * 1000:.2f} ms")
    row("request/reply round trip, median", ours, "ms", reference=ref)
    print(f"  {'request/reply round trip, p95':<48} {sorted(rtts)[int(0.95 * (len(rtts) - 1))] * 1000:>10.4g} ms")
    capacity = 1.0 / _air(codec.MAX_FRAME + PUBLISH_HEADER.size)
    print(f"  {'broadcast throughput (118-byte frames)':<48} {rate:>10.4g} frames/s   channel capacity "
          f"{capacity:>8.4g} frames/s   share {rate / capacity:>5.2f}   delivered {delivered:.0%}")
    print(f"  {'  as payload bit rate':<48} {rate * codec.MAX_FRAME * 8 / 1000:>10.4g} kbit/s of 250 kbit/s on air")
    _frame_sizes()
    with RadioThread(RadioConfig(modules=11, latency_s=LATENCY_S)) as radio:
        got, offered, busy = asyncio.run(_ten_rovers(radio, 2.0 if quick else 10.0, 2.0))
    row("ten rovers, signed states delivered at one listener", got, "frames/s", reference=offered)
    print(f"  {'  channel busy with those states':<48} {busy:>10.2%}   states the channel could carry at 10 "
          f"rovers: {1.0 / _air(len(Signer(bytes(32), 1).seal(VehicleState(1, 1.0, 2.0))) + 3) / 10:.0f} Hz each")


if __name__ == "__main__":
    main()
