"""Autopilot link: command → ack latency and mission upload time over loopback TCP.

Both against a `sightlink-sim vehicle` subprocess. The reference is a bare synchronous
client in this process (one socket, pymavlink's parser, no reader thread, no retries), so
the ratio shows what `rover.autopilot.Autopilot`'s thread, queues and checks cost.
A last figure uploads through a link that drops 10 % of the mission messages.
"""

from __future__ import annotations

import socket
import statistics
import subprocess
import sys
import time

from pymavlink.dialects.v20 import ardupilotmega as mav

from common import row
from rover.autopilot import Autopilot

HOME = "47.3977,8.5456,488"


def _sim(*args: str) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, "-m", "sim.cli", "vehicle", "--home", HOME,
                             "--listen", "tcp:127.0.0.1:0", *args],
                            stdout=subprocess.PIPE, text=True)
    return proc, proc.stdout.readline().split()[1]


class _Bare:
    """The reference: send, then read the socket until the expected answer parses."""

    def __init__(self, address: str):
        host, port = address.split(":")[1:]
        self.sock = socket.create_connection((host, int(port)))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.mav = mav.MAVLink(None, srcSystem=250, srcComponent=190)
        self.parser = mav.MAVLink(None)

    def send(self, msg) -> None:
        self.sock.sendall(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def until(self, kind: str):
        while True:
            for msg in self.parser.parse_buffer(self.sock.recv(4096)) or []:
                if msg.get_type() == kind:
                    return msg

    def command(self) -> None:
        self.send(self.mav.command_long_encode(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0))
        while self.until("COMMAND_ACK").command != mav.MAV_CMD_DO_SET_MODE:
            pass

    def upload(self, points) -> None:
        items = [points[0]] + list(points)
        self.send(self.mav.mission_count_encode(1, 1, len(items), 0))
        while True:
            for msg in self.parser.parse_buffer(self.sock.recv(4096)) or []:
                if msg.get_type() == "MISSION_REQUEST_INT":
                    lat, lon = items[msg.seq]
                    self.send(self.mav.mission_item_int_encode(
                        1, 1, msg.seq, 6, 16, 0, 1, 0, 0, 0, 0, round(lat * 1e7), round(lon * 1e7), 0, 0))
                elif msg.get_type() == "MISSION_ACK":
                    return


def _latencies(fn, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _p95(values: list[float]) -> float:
    return sorted(values)[int(0.95 * (len(values) - 1))]


def main(quick: bool = False) -> None:
    n_cmd = 50 if quick else 300
    n_wp = 20 if quick else 100
    points = [(47.3977 + 1e-5 * i, 8.5456 + 1e-5 * (i % 7)) for i in range(n_wp)]
    proc, address = _sim()
    try:
        bare = _Bare(address)
        with Autopilot(address) as ap:
            ap.wait_connected(10)
            ours = _latencies(lambda: ap.command_long(mav.MAV_CMD_DO_SET_MODE, 1, 4), n_cmd)
            ref = _latencies(bare.command, n_cmd)
            row("command -> ack, median", statistics.median(ours) * 1e3, "ms",
                statistics.median(ref) * 1e3)
            row("command -> ack, p95", _p95(ours) * 1e3, "ms", _p95(ref) * 1e3)
            t_ours = min(_latencies(lambda: ap.upload_mission(points), 3))
            t_ref = min(_latencies(lambda: bare.upload(points), 3))
            row(f"mission upload, {n_wp} waypoints", t_ours * 1e3, "ms", t_ref * 1e3)
        bare.sock.close()
    finally:
        proc.terminate()
        proc.wait()
    proc, address = _sim("--drop-rate", "0.1", "--seed", "1")
    try:
        with Autopilot(address) as ap:
            ap.wait_connected(10)
            t0 = time.perf_counter()
            ap.upload_mission(points, item_timeout=0.25, timeout=120)
            row(f"mission upload, {n_wp} waypoints, 10 % loss", (time.perf_counter() - t0) * 1e3,
                "ms", target="completes (per-item retry)")
    finally:
        proc.terminate()
        proc.wait()


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
