"""Real ArduPilot Rover SITL as a vehicle of a simulated mission, kept off every network but loopback.

`ardurover` binds its serial ports (TCP 5760+), its RC input (UDP 5501) and more on *all*
interfaces, whatever its command line says. So it runs in a network namespace of its own that
has only loopback (`unshare -rn`, then `ip link set lo up`), and a small relay (`relay`, this
module run as `python -m sim.sitl relay ...`) runs beside it in that namespace: it inherits
listening sockets that stay bound on the host's 127.0.0.1 and pipes each client to one of
ardurover's telemetry ports. The relay also holds SERIAL0 itself: ardurover simulates nothing
until SERIAL0 has a client, and SERIAL0 (MAVLINK_COMM_0) would take unsigned messages even
with a signing key. `start_ardupilot` starts one such vehicle among a mission's processes;
the SITL tests (tests/sitl/backends.py) start theirs with the same relay.
"""

from __future__ import annotations

import contextlib
import os
import selectors
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from planning.errors import SightlinkError

#: how long ardurover may take to open its ports
START_TIMEOUT = 30.0


def ardupilot_skip_reason(binary: str | None = None, defaults: str | None = None) -> str | None:
    """Why real ArduPilot SITL cannot run here (None when it can); by default from the
    environment's ARDUPILOT_SITL_BIN and ARDUPILOT_SITL_DEFAULTS."""
    binary = binary or os.environ.get("ARDUPILOT_SITL_BIN")
    if not binary:
        return "real ArduPilot SITL needs ARDUPILOT_SITL_BIN (an ardurover SITL binary)"
    defaults = defaults or os.environ.get("ARDUPILOT_SITL_DEFAULTS") or default_parameters(binary)
    if not os.access(binary, os.X_OK):
        return f"{binary} is not an executable"
    if not defaults or not os.path.isfile(defaults):
        return f"no ArduPilot defaults file ({defaults or 'set ARDUPILOT_SITL_DEFAULTS'})"
    if shutil.which("ip") is None:
        return "`ip` (iproute2) is needed to bring up loopback in ardurover's namespace"
    if shutil.which("unshare") is None or subprocess.run(["unshare", "-rn", "true"], capture_output=True).returncode:
        return "ardurover binds all interfaces and `unshare -rn` (a loopback-only namespace) is unavailable"
    return None


def default_parameters(binary: str) -> str | None:
    """rover.parm of the ArduPilot tree `binary` was built in (build/sitl/bin/ardurover), if there."""
    root = Path(binary).resolve().parents[3] if len(Path(binary).resolve().parents) > 3 else None
    parm = root / "Tools" / "autotest" / "default_params" / "rover.parm" if root else None
    return str(parm) if parm is not None and parm.is_file() else None


def start_ardupilot(processes, name: str, binary: str, defaults: str | None, home: tuple[float, float], *,
                    speedup: float = 1.0, instance: int = 0, sysid: int = 1, directory: Path) -> str:
    """Start ardurover at `home` as process `name` of `processes` (sim.processes.Processes);
    returns the MAVLink address (tcp:127.0.0.1:PORT) of its telemetry port SERIAL1."""
    reason = ardupilot_skip_reason(binary, defaults)
    if reason is not None:
        raise SightlinkError(f"--ardupilot: {reason}")
    defaults = defaults or default_parameters(binary)
    work = Path(directory) / name
    work.mkdir(parents=True, exist_ok=True)
    extra = work / "mission.parm"
    # the GCS failsafe on: the daemon's heartbeats keep it quiet, a dead daemon's vehicle holds
    extra.write_text(f"MAV_SYSID {sysid}\nWP_RADIUS 1.0\nFS_GCS_ENABLE 1\n")
    listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    listener.bind(("127.0.0.1", 0))
    listener.listen(8)
    port = listener.getsockname()[1]
    sitl = [binary, "--model", "rover", "--speedup", f"{speedup:g}", "-I0",
            "--home", f"{home[0]:.9f},{home[1]:.9f},0,0", "--defaults", f"{defaults},{extra}", "-w"]
    relay_argv = [sys.executable, "-m", "sim.sitl", "relay", "5760", f"{listener.fileno()}:5762", "--", *sitl]
    argv = ["unshare", "-rn", "sh", "-c", 'ip link set lo up && exec "$0" "$@"', *relay_argv]
    try:
        proc = processes.spawn(name, argv, python=False, pass_fds=(listener.fileno(),), cwd=str(work))
    finally:
        listener.close()  # the relay holds it now
    deadline = time.monotonic() + START_TIMEOUT + 10
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if line.startswith("relaying "):
            return f"tcp:127.0.0.1:{port}"
        if not line and proc.poll() is not None:
            break
    raise SightlinkError(f"ArduPilot SITL {name} did not start: {processes.log_tail(name)}")


def relay(serial0: int, pairs: list[tuple[int, int]], sitl: list[str]) -> int:
    """Inside ardurover's namespace: pipe each inherited listening socket to a local port.

    ardurover simulates nothing until its SERIAL0 port has a client, and SERIAL0 is
    MAVLINK_COMM_0, on which ArduPilot takes unsigned messages even with a signing key
    (GCS_Signing.cpp, meant for a USB cable). So the relay itself holds SERIAL0 (and
    discards what it says), and the handle's addresses are SERIAL1 and SERIAL2, telemetry
    ports like the one a companion computer uses. Each outside client gets its own
    connection to its port, opened when it comes, so it hears the vehicle from then on. A
    serial port serves one client at a time (UARTDriver::_check_connection): a second one
    is connected but neither heard nor answered until the first leaves.
    """
    child = subprocess.Popen(sitl, stdout=subprocess.DEVNULL, stderr=sys.stderr)
    sel = selectors.DefaultSelector()
    deadline = time.monotonic() + START_TIMEOUT

    def connect(port: int) -> socket.socket | None:
        """A connection to ardurover's `port` once it listens (None: it died or never did)."""
        while True:
            try:
                return socket.create_connection(("127.0.0.1", port), timeout=1.0)
            except OSError:
                if child.poll() is not None or time.monotonic() > deadline:
                    print(f"ardurover did not open port {port}", file=sys.stderr)
                    child.kill()
                    return None
                time.sleep(0.1)

    console = connect(serial0)
    if console is None:
        return 1
    sel.register(console, selectors.EVENT_READ, ("drain", serial0))
    for fd, port in pairs:
        listener = socket.socket(fileno=fd)
        listener.setblocking(False)
        # wait until ardurover listens on the port, then leave it: a link opened now and
        # handed on later would give its client everything queued since boot (old
        # heartbeats, positions and texts) before the present
        probe = connect(port)
        if probe is None:
            return 1
        probe.close()
        sel.register(listener, selectors.EVENT_READ, ("listen", port))
        print(f"relaying 127.0.0.1:{listener.getsockname()[1]} -> ardurover {port}", flush=True)
    peers: dict[socket.socket, socket.socket] = {}

    def close(sock: socket.socket) -> None:
        other = peers.pop(sock, None)
        for s in (sock, other):
            if s is None:
                continue
            peers.pop(s, None)
            with contextlib.suppress(KeyError, ValueError):
                sel.unregister(s)
            s.close()

    signal.signal(signal.SIGTERM, lambda *_: child.terminate())
    while child.poll() is None:
        for key, _ in sel.select(timeout=0.2):
            kind, port = key.data
            if kind == "drain":
                try:
                    if not console.recv(65536):
                        sel.unregister(console)
                except OSError:
                    sel.unregister(console)
                continue
            if kind == "listen":
                try:
                    conn, _ = key.fileobj.accept()
                except OSError:
                    continue
                try:
                    inner = socket.create_connection(("127.0.0.1", port), timeout=1.0)
                except OSError:
                    conn.close()
                    continue
                for s in (conn, inner):
                    s.settimeout(5.0)  # a reader that stalls this long is gone
                    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                peers[conn], peers[inner] = inner, conn
                sel.register(conn, selectors.EVENT_READ, ("pipe", port))
                sel.register(inner, selectors.EVENT_READ, ("pipe", port))
                continue
            sock = key.fileobj
            try:
                data = sock.recv(65536)
            except OSError:
                data = b""
            if not data:
                close(sock)
                continue
            try:
                peers[sock].sendall(data)
            except OSError:
                close(sock)
    return child.returncode or 0


if __name__ == "__main__":
    if len(sys.argv) > 3 and sys.argv[1] == "relay" and "--" in sys.argv:
        split = sys.argv.index("--")
        pairs = [tuple(map(int, spec.split(":"))) for spec in sys.argv[3:split]]
        sys.exit(relay(int(sys.argv[2]), pairs, sys.argv[split + 1:]))
    print("usage: python -m sim.sitl relay SERIAL0_PORT FD:PORT... -- ardurover ARGS...", file=sys.stderr)
    sys.exit(2)
