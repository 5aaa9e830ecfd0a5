"""Real gpsd for tests: gpsfake replaying an NMEA file on a loopback port.

`gpsfake -P PORT -1 -c CYCLE FILE` starts its own gpsd on 127.0.0.1:PORT and feeds it the
file, one sentence every CYCLE seconds, once a client has connected. Tests that need it are
skipped when gpsfake is not installed (Debian: gpsd, gpsd-clients).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import time

import pytest

from helpers import free_port

needs_gpsfake = pytest.mark.skipif(shutil.which("gpsfake") is None, reason="gpsfake not installed (gpsd-clients)")


@contextlib.contextmanager
def gpsfake(path, port: int | None = None, cycle: float = 0.1):
    """Run gpsfake on `path`; yields the port (clients must retry until it listens).
    gpsd and gpsfake are stopped afterwards.

    A port picked free can be taken by another gpsd before ours binds it (tests of other
    areas run gpsfake too); gpsfake then exits ("daemon died") within about 2 s, and a
    fresh port is tried, unless the caller fixed the port.
    """
    for attempt in range(5):
        chosen = port or free_port()
        proc = subprocess.Popen(["gpsfake", "-q", "-P", str(chosen), "-1", "-c", str(cycle), str(path)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
        try:
            proc.wait(timeout=3.0)  # no probing connection: gpsfake feeds its first client
        except subprocess.TimeoutExpired:
            break
        err = proc.stderr.read().decode()[-400:]
        proc.stderr.close()
        if port is not None or attempt == 4:
            raise RuntimeError(f"gpsfake exited: {err}")
    try:
        yield chosen
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)  # gpsfake and the gpsd it started
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)
        proc.stderr.close()


def watch(port: int, seconds: float, classes=("TPV", "SKY")) -> list[dict]:
    """gpsd's own JSON reports for `seconds` (a plain socket client, independent of gpsd-py3)."""
    out: list[dict] = []
    buffer = b""
    deadline = time.monotonic() + 20
    while True:
        try:
            s = socket.create_connection(("127.0.0.1", port), timeout=2)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)
    with s:
        s.sendall(b'?WATCH={"enable":true,"json":true}\n')
        s.settimeout(0.2)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                chunk = s.recv(65536)
            except TimeoutError:
                continue
            if not chunk:
                break
            buffer += chunk
            *lines, buffer = buffer.split(b"\n")
            for line in lines:
                report = json.loads(line)
                if report.get("class") in classes:
                    out.append(report)
    return out
