"""Request/reply round trip and broadcast throughput over XBee, through the emulator at 250 kbit/s.

Two emulated modules (`sim.radio`, no loss, 2 ms latency, one shared channel at 250 kbit/s),
each opened by an `XBeeTransport` (digi-xbee on a pseudo-terminal), in this process.

- Round trip: `request` of a 64-byte payload (an order part's size) to a handler that echoes it.
  Reference: the same exchange done with digi-xbee's own blocking API (`send_data_64` there and
  back from the data callback), on the same modules. The floor is the radio's: two unicast air
  times plus twice the latency.
- Throughput: 69-byte broadcasts (a 66-byte frame under a 3-byte air header) published as fast
  as the transport's window allows, counted at the receiver. Reference: the channel's capacity,
  one frame per `air_time(69)`.
"""

from __future__ import annotations

import asyncio
import statistics
import threading
import time

from common import row

from comms.transport import FleetKeys, Reply
from comms.xbee_transport import XBeeConfig, XBeeTransport, air_time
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
    await asyncio.gather(*(a.publish(KEYS.beacon(1), bytes(66)) for _ in range(burst)))
    deadline = time.monotonic() + 5
    while received < burst and time.monotonic() < deadline:
        await asyncio.sleep(0.01)
    elapsed = last[0] - t0
    await a.close()
    await b.close()
    return rtts, received / elapsed, received / burst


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
    capacity = 1.0 / air_time(69)
    print(f"  {'broadcast throughput (66-byte frames)':<48} {rate:>10.4g} frames/s   channel capacity "
          f"{capacity:>8.4g} frames/s   share {rate / capacity:>5.2f}   delivered {delivered:.0%}")
    print(f"  {'  as payload bit rate':<48} {rate * 66 * 8 / 1000:>10.4g} kbit/s of 250 kbit/s on air")


if __name__ == "__main__":
    main()
