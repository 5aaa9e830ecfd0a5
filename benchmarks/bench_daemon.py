"""The rover daemon's CPU share at idle: the live network against an order-only daemon.

Four vehicle simulators and four `sightlink-rover` daemons with a roster (states at 2 Hz,
sensing at 2 Hz, a validity round every 2 s from each rover, local recovery armed) over Zenoh
on loopback, three units beaconing at 1 Hz; the reference is the same four daemons without a
roster (orders only), run in the same process one after the other. Nothing moves: this is
what a fleet costs while all is well. The figure is CPU seconds (user + system, from
/proc/<pid>/stat) per wall second of each daemon, over a window that starts after the
daemons have settled; the ratio is reference / live (below 1: the live network costs more).

    python benchmarks/bench_daemon.py [--quick]
"""

from __future__ import annotations

import asyncio
import os
import pathlib
import signal
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import load, row, table_row  # noqa: E402
from sim.processes import free_port  # noqa: E402

ROVERS = {1: (10.0, 10.0), 2: (10.0, 50.0), 3: (50.0, 10.0), 4: (30.0, 30.0)}
UNITS = {10: (20.0, 20.0), 11: (80.0, 20.0), 12: (20.0, 80.0)}
TICK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK  # utime, stime


def measure(live: bool, window_s: float, settle_s: float) -> list[float]:
    """CPU share of each rover daemon over `window_s` seconds."""
    from comms.auth import Signer, fleet_key
    from comms.messages import UnitBeacon
    from comms.transport import FleetKeys
    from comms.zenoh_transport import ZenohSettings, ZenohTransport
    from planning.loaders import load_world
    from rover.config import config_text

    world = load_world("field")
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="bench-daemon-"))
    master = os.urandom(32)
    (tmp / "master.key").write_text(master.hex())
    (tmp / "master.key").chmod(0o600)
    hub = free_port()
    ports = {v: free_port() for v in ROVERS}
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    procs: list[subprocess.Popen] = []
    daemons: list[subprocess.Popen] = []
    try:
        for v, xy in ROVERS.items():
            lat, lon = world.to_geo([xy])[0]
            sim = subprocess.Popen([sys.executable, "-m", "sim.cli", "vehicle", "--home", f"{lat:.9f},{lon:.9f},0",
                                    "--listen", "tcp:127.0.0.1:0", "--sysid", str(v)], cwd=ROOT, env=env,
                                   stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            procs.append(sim)
            address = sim.stdout.readline().split()[-1]
            tables = {"roster": {"vehicles": list(ROVERS), "units": list(UNITS)}} if live else {}
            cfg = tmp / f"rover{v}.toml"
            cfg.write_text(config_text(v, "bench", "field", address, key_file=str(tmp / "master.key"),
                                       listen=[f"tcp/127.0.0.1:{ports[v]}"],
                                       connect=[f"tcp/127.0.0.1:{hub}"] +
                                               [f"tcp/127.0.0.1:{ports[w]}" for w in ROVERS if w < v],
                                       tables=tables))
            d = subprocess.Popen([sys.executable, "-m", "rover.daemon", "--config", str(cfg)], cwd=ROOT, env=env,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            procs.append(d)
            daemons.append(d)

        async def beacons() -> list[float]:
            key = fleet_key(master)
            keys = FleetKeys("bench")
            signers = {u: Signer(key, u) for u in UNITS}
            async with ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{hub}",))) as t:
                t0 = time.monotonic()
                start: list[float] = []
                while True:
                    now = time.monotonic() - t0
                    if not start and now >= settle_s:
                        start = [_cpu_s(d.pid) for d in daemons]
                        w0 = time.monotonic()
                    if start and time.monotonic() - w0 >= window_s:
                        wall = time.monotonic() - w0
                        return [(_cpu_s(d.pid) - c) / wall for d, c in zip(daemons, start)]
                    for u, (x, y) in UNITS.items():
                        await t.publish(keys.beacon(u), signers[u].seal(UnitBeacon(u, x, y, fix=1)))
                    await asyncio.sleep(1.0)

        shares = asyncio.run(beacons())
        assert all(d.poll() is None for d in daemons), "a daemon exited during the measurement"
        return shares
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()


def main(quick: bool = False) -> None:
    window, settle = (10.0, 8.0) if quick else (30.0, 12.0)
    print(f"rover daemon CPU share at idle, 4 rovers over Zenoh, {window:g} s window ({load()})")
    reference = measure(False, window, settle)
    live = measure(True, window, settle)
    ref, ours = statistics.median(reference), statistics.median(live)
    row("orders only (no roster), median daemon", ref * 100, "% of a core")
    row("live network (roster, validity, recovery)", ours * 100, "% of a core")
    print(f"  per daemon, live: {', '.join(f'{s * 100:.1f} %' for s in live)}")
    table_row("rover daemon CPU at idle, live network (4 rovers)", "as low as it goes",
              f"{ours * 100:.1f} % of a core", ratio=ref / ours if ours > 0 else None,
              reference=f"orders only {ref * 100:.1f} %")


if __name__ == "__main__":
    main("--quick" in sys.argv)
