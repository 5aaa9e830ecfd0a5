"""The validity protocol between real processes over Zenoh on loopback.

Four vehicles in a chain 1-2-3-4, each a separate process running `comms.validity` over its
own Zenoh session; what each sees changes while they run (a unit walks out of sight and
back), and every vehicle's published reports must follow the truth.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from comms.auth import Verifier, generate_key
from comms.codec import Rejection
from comms.messages import ValidityReport
from comms.protocol import Roster
from comms.transport import FleetKeys
from comms.zenoh_transport import ZenohSettings, ZenohTransport

ROOT = Path(__file__).resolve().parent.parent
VEHICLES = (1, 2, 3, 4)
UNITS = (10, 11, 12)


def free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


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
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    procs = []
    for k, vid in enumerate(VEHICLES):
        others = ",".join(f"tcp/127.0.0.1:{p}" for p in ports[:k])  # a full mesh: each connects to those before it
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "tests.validity_peer", "--id", str(vid), "--vehicles", ",".join(map(str, VEHICLES)),
             "--units", ",".join(map(str, UNITS)), "--key", key.hex(), "--listen", f"tcp/127.0.0.1:{ports[k]}",
             "--connect", others, "--views", str(views), "--period", "0.5"],
            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))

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
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                _, err = p.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                err = ""
            assert "Traceback" not in (err or ""), err
    print(phases)
