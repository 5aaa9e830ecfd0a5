"""The validity protocol between real processes over Zenoh on loopback.

Four vehicles in a chain 1-2-3-4, each a separate process running `comms.validity` over its
own Zenoh session; what each sees changes while they run (a unit walks out of sight and
back), and every vehicle's published reports must follow the truth.
"""

from __future__ import annotations

import asyncio
import json
import os
import time
from pathlib import Path

import pytest

from comms.auth import Verifier, generate_key
from comms.codec import Rejection
from comms.messages import ValidityReport
from comms.protocol import Roster
from comms.transport import FleetKeys
from comms.zenoh_transport import ZenohSettings, ZenohTransport
from helpers import free_ports, start_module, stop_processes

VEHICLES = (1, 2, 3, 4)
UNITS = (10, 11, 12)


def write_views(path: Path, views: dict[int, tuple[list[int], list[int]]]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({str(k): v for k, v in views.items()}))
    os.replace(tmp, path)


def chain_views(unit_12_seen: bool) -> dict[int, tuple[list[int], list[int]]]:
    return {1: ([2], [10]), 2: ([1, 3], []), 3: ([2, 4], [11]), 4: ([3], [12] if unit_12_seen else [])}


@pytest.mark.slow
def test_every_vehicle_follows_the_truth_as_a_unit_walks_out_of_sight_and_back(tmp_path):
    key = generate_key()
    roster = Roster(VEHICLES, UNITS)
    ports = free_ports(len(VEHICLES) + 1)
    views = tmp_path / "views.json"
    write_views(views, chain_views(True))
    procs = []
    for k, vid in enumerate(VEHICLES):
        others = ",".join(f"tcp/127.0.0.1:{p}" for p in ports[:k])  # a full mesh: each connects to those before it
        procs.append(start_module(
            "tests.validity_peer", "--id", str(vid), "--vehicles", ",".join(map(str, VEHICLES)),
            "--units", ",".join(map(str, UNITS)), "--key", key.hex(), "--listen", f"tcp/127.0.0.1:{ports[k]}",
            "--connect", others, "--views", str(views), "--period", "0.5"))

    async def watch() -> list[tuple[str, float]]:
        verifier = Verifier(key)
        latest: dict[int, tuple[float, ValidityReport]] = {}
        keys = FleetKeys("validity")
        observer = ZenohTransport(ZenohSettings(connect=tuple(f"tcp/127.0.0.1:{p}" for p in ports[:len(VEHICLES)])))

        def on_report(_key: str, payload: bytes) -> None:
            frame = verifier.decode(payload)
            assert not isinstance(frame, Rejection), frame
            latest[frame.sender] = (time.monotonic(), frame.message)

        async def until(valid: bool, missing: set[int], since: float, timeout: float) -> float:
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                fresh = {v: r for v, (t, r) in latest.items() if t > since}
                if len(fresh) == len(VEHICLES) and all(
                        r.valid == valid and roster.ids(r.missing) == missing for r in fresh.values()):
                    return time.monotonic() - since
                await asyncio.sleep(0.05)
            raise AssertionError(f"reports did not become valid={valid} missing={missing}: "
                                 f"{ {v: (r.valid, roster.ids(r.missing)) for v, (_, r) in latest.items()} }")

        async with observer:
            observer.subscribe(keys.validity_report(), on_report)
            phases = []
            t0 = time.monotonic()
            phases.append(("start", await until(True, set(), t0, 30)))
            t1 = time.monotonic()
            write_views(views, chain_views(False))
            phases.append(("unit out of sight", await until(False, {12}, t1, 10)))
            t2 = time.monotonic()
            write_views(views, chain_views(True))
            phases.append(("unit back", await until(True, set(), t2, 10)))
            return phases

    try:
        phases = asyncio.run(watch())
    finally:
        for err in stop_processes(procs):
            assert "Traceback" not in err, err
    print(phases)


@pytest.mark.slow
def test_rounds_over_xbee_radios_that_reach_only_their_neighbours():
    """Four real digi-xbee transports on the emulator, 50 m apart with a 60 m radio range (so a
    frame reaches only the next vehicle), 8 % of radio packets lost (a signed frame takes two
    packets at NP 73, so ≈ 15 % of frames): every vehicle's rounds decide right: valid while
    unit 12 is seen, invalid once it is not."""
    from comms.auth import Signer
    from comms.messages import Mode, VehicleState
    from comms.protocol import ProtocolParams, ValidityNode
    from comms.validity import ValidityService
    from comms.xbee_transport import XBeeConfig, XBeeTransport
    from sim.radio import RadioConfig, RadioThread

    key = generate_key()
    roster = Roster(VEHICLES, UNITS)
    keys = FleetKeys("validity")
    views = chain_views(True)

    async def run(radio: RadioThread):
        transports = [XBeeTransport(XBeeConfig(port=radio.ports[k]), keys) for k in range(len(VEHICLES))]
        services = []
        for vid, t in zip(VEHICLES, transports):
            await t.open()
            # each vehicle's state broadcast teaches its neighbours its module's address
            await t.publish(keys.state(vid), Signer(key, vid).seal(VehicleState(vid, 0.0, 0.0, 0.0, Mode.HOLD)))
        for vid, t in zip(VEHICLES, transports):
            node = ValidityNode(vid, roster, ProtocolParams(budget_ms=3000, retry_ms=200))
            service = ValidityService(node, t, keys, Signer(key, vid), Verifier(key), period_s=1.0, min_gap_s=0.2)
            service.observe(*views[vid])
            services.append(service)
        tasks = [asyncio.create_task(s.run()) for s in services]
        decided: dict[int, list[bool]] = {v: [] for v in VEHICLES}
        for s in services:
            s.on_decision = lambda d, v=s.node.me: decided[v].append(d.valid)
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and min(len(d) for d in decided.values()) < 3:
            await asyncio.sleep(0.1)
        for s in services:  # unit 12 walks out of vehicle 4's sight
            s.observe(*chain_views(False)[s.node.me])
        marks = {v: len(d) for v, d in decided.items()}
        while time.monotonic() < deadline + 20 and min(len(decided[v]) - marks[v] for v in VEHICLES) < 3:
            await asyncio.sleep(0.1)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        stats = [t.stats() for t in transports]
        for t in transports:
            await t.close()
        return decided, marks, stats

    config = RadioConfig(modules=len(VEHICLES), range=60.0, loss=0.08, seed=3,
                         at={k: (50.0 * k, 0.0) for k in range(len(VEHICLES))})
    with RadioThread(config) as radio:
        decided, marks, stats = asyncio.run(run(radio))
    for v in VEHICLES:
        before, after = decided[v][:marks[v]], decided[v][marks[v] + 1:]  # one round may straddle the change
        assert len(before) >= 3 and len(after) >= 2, decided
        # with loss a round may come out invalid for a valid state, never the other way round
        assert sum(before) >= len(before) - 1, (v, before)
        assert not any(after), (v, after)
