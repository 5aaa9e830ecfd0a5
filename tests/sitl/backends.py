"""Vehicles for the SITL tests: the MAVLink rover simulator, or real ArduPilot Rover SITL.

`start_vehicle(backend, ...)` starts one vehicle and returns a `VehicleHandle` with two
MAVLink addresses on loopback: `address` for the code under test (the rover daemon or
`rover.autopilot.Autopilot`) and `observer_address`, an independent second client that sees
the same vehicle, so a test can read the true position and mode without going through the
code it tests.

Ports. The handle binds both listening sockets itself (port 0, so the kernel picks a free
port) and keeps them for its whole life; the vehicle process inherits them. Nothing can take
a port between picking and binding, and `restart()` after `kill()` comes back on the same
address. While the vehicle is down, connections to it are accepted and closed at once, as
close to "connection refused" as a held socket allows.

Backends:
- "sim": `python -m sim.cli vehicle --listen-fd ... --one-client` (sim/vehicle/), always
  available; like ardurover's serial ports, each address serves one client at a time.
  Its `--state` file keeps parameters, signing key, fence and mission across `restart()`,
  as ArduPilot's storage does.
- "ardupilot": an `ardurover` binary from ARDUPILOT_SITL_BIN with the defaults file
  ARDUPILOT_SITL_DEFAULTS (ArduPilot's Tools/autotest/default_params/rover.parm). ardurover
  binds its serial ports (TCP 5760+), its RC input (UDP 5501) and more on *all* interfaces,
  whatever its command line says. So it runs in a network namespace of its own that has
  only loopback (`unshare -rn`, then `ip link set lo up`): nothing outside the namespace can
  reach any of its ports. A small relay (this file run as a script) runs in the same
  namespace, inherits the handle's two listening sockets, which stay bound in the host's
  namespace, and pipes bytes between them and ardurover's SERIAL1 (5762) and SERIAL2
  (5763); it holds SERIAL0 (5760) itself, see `sim.sitl.relay` for why. ardurover itself only
  ever sees connections from 127.0.0.1 inside the namespace.
  Parameters go in as an extra defaults file after ARDUPILOT_SITL_DEFAULTS; `-w` wipes
  stored parameters at the first start, `restart()` keeps them (eeprom.bin in the work
  directory), as a real autopilot does across a reboot.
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
import tempfile
import threading
import time
from dataclasses import dataclass, field

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
DEFAULT_HOME = (47.3977, 8.5456)
BACKENDS = ("sim", "ardupilot")
#: speed-up per backend for tests that do not ask: ArduPilot's EKF takes ~40 simulated seconds
SPEEDUP = {"sim": 4.0, "ardupilot": 5.0}

#: how long a vehicle may take to print its addresses / accept its first client
START_TIMEOUT = 30.0


def ardupilot_skip_reason() -> str | None:
    """Why the "ardupilot" backend cannot run here, or None when it can."""
    binary = os.environ.get("ARDUPILOT_SITL_BIN")
    defaults = os.environ.get("ARDUPILOT_SITL_DEFAULTS")
    if not binary or not defaults:
        return ("real ArduPilot SITL needs ARDUPILOT_SITL_BIN (an ardurover SITL binary) and "
                "ARDUPILOT_SITL_DEFAULTS (Tools/autotest/default_params/rover.parm)")
    if not os.access(binary, os.X_OK):
        return f"ARDUPILOT_SITL_BIN={binary} is not an executable"
    if not os.path.isfile(defaults):
        return f"ARDUPILOT_SITL_DEFAULTS={defaults} does not exist"
    if shutil.which("ip") is None:
        return "`ip` (iproute2) is needed to bring up loopback in ardurover's namespace"
    if shutil.which("unshare") is None or subprocess.run(
            ["unshare", "-rn", "true"], capture_output=True).returncode != 0:
        return "ardurover binds all interfaces and `unshare -rn` (a loopback-only namespace) is unavailable"
    return None


def _listening_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    sock.listen(8)
    sock.set_inheritable(True)
    return sock


class _Refuser:
    """While the vehicle is down: accept and close every connection to the held sockets."""

    def __init__(self, socks: list[socket.socket]):
        self._stop = threading.Event()
        self._socks = socks
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        with selectors.DefaultSelector() as sel:
            for s in self._socks:
                sel.register(s, selectors.EVENT_READ)
            while not self._stop.is_set():
                for key, _ in sel.select(timeout=0.05):
                    with contextlib.suppress(OSError):
                        conn, _ = key.fileobj.accept()
                        conn.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


@dataclass
class VehicleHandle:
    """One running vehicle: its addresses, and the process behind them."""

    backend: str
    home: tuple[float, float]
    address: str
    observer_address: str
    _argv: list[str]
    _socks: list[socket.socket]
    _cwd: str | None = None
    _tmp: tempfile.TemporaryDirectory | None = None
    _ready_line: str = "listening "
    proc: subprocess.Popen | None = None
    _refuser: _Refuser | None = None
    _log: object = field(default=None, repr=False)

    # ------------------------------------------------------------ life cycle
    def _spawn(self) -> None:
        fds = [s.fileno() for s in self._socks]
        env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
        if self._log is None:
            self._log = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(self._argv, stdout=subprocess.PIPE, stderr=self._log,
                                     text=True, pass_fds=fds, env=env, cwd=self._cwd,
                                     start_new_session=True)
        # a thread reads stdout to the end (the process must never block on a full pipe) and
        # signals once every listening socket is being served
        ready = threading.Event()
        threading.Thread(target=_watch, args=(self.proc.stdout, self._ready_line, len(fds), ready),
                         daemon=True).start()
        deadline = time.monotonic() + START_TIMEOUT
        while not ready.wait(0.1):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.kill()
                raise RuntimeError(f"{self.backend} vehicle did not start: {self.stderr()[-2000:]}")

    def kill(self) -> None:
        """SIGKILL the vehicle (and, for ArduPilot, its relay): the autopilot is gone at once."""
        if self.proc is not None and self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        if self._refuser is None and self._socks:
            self._refuser = _Refuser(self._socks)

    def restart(self) -> None:
        """Start the vehicle again on the same addresses (after `kill()`, or stopping it)."""
        self.kill()
        self._refuser.close()
        self._refuser = None
        if self.backend == "ardupilot" and "-w" in self._argv:
            self._argv.remove("-w")  # keep parameters set over MAVLink, as across a reboot
        self._spawn()

    def stop(self) -> None:
        """Stop the vehicle and release its addresses."""
        if self.proc is not None and self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                pass
        self.kill()
        if self._refuser is not None:
            self._refuser.close()
            self._refuser = None
        for s in self._socks:
            s.close()
        self._socks = []
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stderr(self) -> str:
        """What the vehicle process wrote on stderr so far (for failure messages)."""
        if self._log is None:
            return ""
        self._log.flush()
        self._log.seek(0)
        text = self._log.read()
        self._log.seek(0, os.SEEK_END)
        return text

    def __enter__(self) -> "VehicleHandle":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _watch(stream, prefix: str, count: int, ready: threading.Event) -> None:
    seen = 0
    with contextlib.suppress(OSError, ValueError):
        for line in stream:
            seen += line.startswith(prefix)
            if seen >= count:
                ready.set()


def _address(sock: socket.socket) -> str:
    host, port = sock.getsockname()[:2]
    return f"tcp:{host}:{port}"


def start_vehicle(backend: str, *, home: tuple[float, float] = DEFAULT_HOME,
                  speedup: float = 1.0, params: dict[str, float] | None = None,
                  instance: int = 0, **sim_options) -> VehicleHandle:
    """Start a vehicle of `backend` ("sim" or "ardupilot") at `home` (lat, lon).

    `params` are autopilot parameters set before start (ArduPilot names, e.g. WP_RADIUS).
    `instance` separates several ArduPilot vehicles (their `-I`, hence system files); the
    simulator ignores it. `sim_options` are the simulator's own command-line options with
    `_` for `-` (drop_rate=0.25 → --drop-rate 0.25); True is a bare flag. ArduPilot takes
    `sim_options` too where ardurover has the option (e.g. model="rover").
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    socks = [_listening_socket(), _listening_socket()]
    try:
        if backend == "sim":
            tmp = tempfile.TemporaryDirectory(prefix="simvehicle-")
            argv = [sys.executable, "-m", "sim.cli", "vehicle",
                    "--home", f"{home[0]},{home[1]}", "--speedup", str(speedup),
                    "--state", os.path.join(tmp.name, "storage.json")]
            for s in socks:
                argv += ["--listen-fd", str(s.fileno())]
            for name, value in (params or {}).items():
                argv += ["--param", f"{name}={value}"]
            sim_options.setdefault("arm_delay", 3.0)  # simulated seconds to a position estimate
            sim_options.setdefault("one_client", True)  # as ardurover's serial ports
            argv += _options(sim_options)
            handle = VehicleHandle("sim", tuple(home), _address(socks[0]), _address(socks[1]),
                                   argv, socks, _tmp=tmp)
        else:
            reason = ardupilot_skip_reason()
            if reason is not None:
                raise RuntimeError(reason)
            tmp = tempfile.TemporaryDirectory(prefix="ardurover-")
            defaults = [os.environ["ARDUPILOT_SITL_DEFAULTS"]]
            if params:
                extra = os.path.join(tmp.name, "test.parm")
                with open(extra, "w") as f:
                    for name, value in params.items():
                        f.write(f"{name} {value}\n")
                defaults.append(extra)
            sitl = [os.environ["ARDUPILOT_SITL_BIN"], "--model", "rover",
                    "--speedup", str(speedup), f"-I{instance}",
                    "--home", f"{home[0]},{home[1]},0,0", "--defaults", ",".join(defaults),
                    "-w", *_options(sim_options)]
            base = 5760 + 10 * instance
            relay = [sys.executable, "-m", "sim.sitl", "relay", str(base),
                     f"{socks[0].fileno()}:{base + 2}", f"{socks[1].fileno()}:{base + 3}", "--", *sitl]
            argv = ["unshare", "-rn", "sh", "-c", 'ip link set lo up && exec "$0" "$@"', *relay]
            handle = VehicleHandle("ardupilot", tuple(home), _address(socks[0]),
                                   _address(socks[1]), argv, socks, _cwd=tmp.name, _tmp=tmp,
                                   _ready_line="relaying ")
        handle._spawn()
        return handle
    except BaseException:
        for s in socks:
            s.close()
        raise


def _options(options: dict) -> list[str]:
    out: list[str] = []
    for name, value in options.items():
        flag = "--" + name.replace("_", "-")
        if value is True:
            out.append(flag)
        elif value is not False and value is not None:
            out += [flag, str(value)]
    return out


# --------------------------------------------------------------------------- readiness
def wait_ready_to_arm(address: str, timeout: float = 120.0, *, source_system: int = 250):
    """Block until the vehicle at `address` has a position estimate (it would arm).

    Event-driven: reads EKF_STATUS_REPORT (ArduPilot streams it at 1 Hz by default) until
    the flags show an absolute horizontal position and no constant-position mode, which is
    what ArduPilot Rover needs to stay armed (Rover/ekf_check.cpp), and GLOBAL_POSITION_INT
    has arrived. Returns that last GLOBAL_POSITION_INT. Raises TimeoutError otherwise.
    """
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(address, source_system=source_system, autoreconnect=True)
    try:
        return _wait_ready(conn, timeout)
    finally:
        conn.close()


def _wait_ready(conn, timeout: float):
    from pymavlink import mavutil

    mav = mavutil.mavlink
    need = mav.EKF_POS_HORIZ_ABS
    deadline = time.monotonic() + timeout
    estimate, position = False, None
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=["EKF_STATUS_REPORT", "GLOBAL_POSITION_INT", "HEARTBEAT"],
                              blocking=True, timeout=min(1.0, max(0.01, deadline - time.monotonic())))
        if msg is None:
            continue
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.type != mav.MAV_TYPE_GCS:
            conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        elif kind == "EKF_STATUS_REPORT":
            estimate = bool(msg.flags & need) and not msg.flags & mav.EKF_CONST_POS_MODE
        elif kind == "GLOBAL_POSITION_INT" and (msg.lat or msg.lon):
            position = msg
        if estimate and position is not None:
            return position
    raise TimeoutError(f"no position estimate within {timeout:.0f} s")
