"""The byte link to the autopilot and the MAVLink 2 session on it.

`MavLink` owns the transport (serial port, TCP, UDP), one reader thread that reopens a lost
TCP/serial link, the ground-station HEARTBEAT at `heartbeat_interval` (the autopilot's GCS
failsafe watches it: a daemon that dies stops it, and ArduPilot holds the vehicle), and the
fan-out of every decoded message to the services (`telemetry`, `commands`, `missions`,
`params`). It knows nothing of what the messages mean.

Sends are serialised by one lock. A `Ticket` groups the sends of one task (starting an
order): once `Ticket.cancel()` has returned, no frame of that ticket is ever written, because
the cancellation and every send take the same lock.

Optional MAVLink 2 signing (`signing_key`, 32 bytes): every frame we send is signed, and
frames from the autopilot without a valid signature are dropped and counted
(`signature_rejects`). Addresses: ``/dev/...`` (serial, `baud`), ``tcp:HOST:PORT``,
``udpin:HOST:PORT`` / ``udp:HOST:PORT`` (listen; replies go to the last sender),
``udpout:HOST:PORT``.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import select
import socket
import threading
import time
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from planning.errors import SightlinkError
from rover.autopilot.errors import Cancelled, LinkDown

log = logging.getLogger(__name__)
mav = mavlink

#: MAVLink 2 signing timestamps count 10 µs units from 2015-01-01 00:00 UTC
_SIGNING_EPOCH = 1420070400


class _Pipe:
    """A byte pipe: read whatever is there within a timeout, write a buffer."""

    def fileno(self) -> int:  # pragma: no cover - overridden
        raise NotImplementedError

    def read(self, timeout: float) -> bytes:
        """Bytes available within `timeout` (b"" if none). Raises EOFError / OSError."""
        ready, _, _ = select.select([self], [], [], timeout)
        return self._recv() if ready else b""

    def _recv(self) -> bytes:  # pragma: no cover - overridden
        raise NotImplementedError

    def write(self, buf: bytes) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


class _TcpPipe(_Pipe):
    def __init__(self, host: str, port: int):
        self.sock = socket.create_connection((host, port), timeout=2.0)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.settimeout(2.0)  # bounded writes: a stuck peer must not hang a command

    def fileno(self) -> int:
        return self.sock.fileno()

    def _recv(self) -> bytes:
        data = self.sock.recv(4096)
        if not data:
            raise EOFError("TCP peer closed the connection")
        return data

    def write(self, buf: bytes) -> None:
        self.sock.sendall(buf)

    def close(self) -> None:
        self.sock.close()


class _UdpPipe(_Pipe):
    def __init__(self, host: str, port: int, listen: bool):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.peer: tuple[str, int] | None = None
        if listen:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((host, port))
        else:
            self.peer = (host, port)
        self.listen = listen

    def fileno(self) -> int:
        return self.sock.fileno()

    def _recv(self) -> bytes:
        try:
            data, addr = self.sock.recvfrom(65535)
        except ConnectionRefusedError:  # ICMP port unreachable from a peer not yet up
            return b""
        if self.listen:
            self.peer = addr
        return data

    def write(self, buf: bytes) -> None:
        if self.peer is None:
            return  # listening and nobody has spoken yet
        try:
            self.sock.sendto(buf, self.peer)
        except ConnectionRefusedError:
            pass

    def close(self) -> None:
        self.sock.close()


class _SerialPipe(_Pipe):
    def __init__(self, device: str, baud: int):
        import serial  # pyserial; imported here so TCP/UDP users need no serial port

        self.port = serial.Serial(device, baud, timeout=0, write_timeout=2.0)

    def fileno(self) -> int:
        return self.port.fileno()

    def _recv(self) -> bytes:
        return bytes(self.port.read(self.port.in_waiting or 1))

    def write(self, buf: bytes) -> None:
        self.port.write(buf)

    def close(self) -> None:
        self.port.close()


def parse_address(address: str, baud: int = 57600) -> tuple[str, Callable[[], _Pipe]]:
    """Check an address and return (kind, factory) where kind is tcp, udpin, udpout, serial."""
    if address.startswith("/dev/"):
        if baud <= 0:
            raise SightlinkError(f"serial baud rate must be positive, got {baud}")
        return "serial", lambda: _SerialPipe(address, baud)
    kind, _, rest = address.partition(":")
    host, _, port_text = rest.rpartition(":")
    kinds = {"tcp": "tcp", "udp": "udpin", "udpin": "udpin", "udpout": "udpout"}
    if kind not in kinds or not host or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise SightlinkError(f"autopilot address must be /dev/..., tcp:HOST:PORT, udpin:HOST:PORT "
                             f"or udpout:HOST:PORT, got {address!r}")
    port = int(port_text)
    kind = kinds[kind]
    if kind == "tcp":
        return kind, lambda: _TcpPipe(host, port)
    return kind, lambda: _UdpPipe(host, port, listen=(kind == "udpin"))


class Ticket:
    """Sends that belong to one task; `cancel()` stops them for good (see the module docstring)."""

    def __init__(self, lock: threading.Lock) -> None:
        self._lock = lock
        self._cancelled = threading.Event()

    @property
    def cancelled(self) -> bool:
        return self._cancelled.is_set()

    def cancel(self) -> None:
        with self._lock:  # waits for a send of this ticket that is under way
            self._cancelled.set()

    def wait(self, seconds: float) -> bool:
        """Sleep up to `seconds`; True (at once) when cancelled meanwhile."""
        return self._cancelled.wait(seconds)


class MavLink:
    """The MAVLink session: reader thread, reconnection, heartbeat, sends, message fan-out."""

    def __init__(self, address: str, *, baud: int = 57600, reconnect_delay: float = 0.5,
                 heartbeat_interval: float = 1.0, source_system: int = 255,
                 source_component: int = mav.MAV_COMP_ID_MISSIONPLANNER,
                 signing_key: bytes | None = None) -> None:
        self.address = address
        self.kind, self._factory = parse_address(address, baud)
        if signing_key is not None and len(signing_key) != 32:
            raise SightlinkError(f"a MAVLink 2 signing key is 32 bytes, got {len(signing_key)}")
        self.reconnect_delay = float(reconnect_delay)
        self.heartbeat_interval = float(heartbeat_interval)
        self.source_system = source_system
        self.source_component = source_component
        self.signing_key = signing_key
        self._send_lock = threading.Lock()
        self._subs_lock = threading.Lock()
        self._subscriptions: list[tuple[frozenset[str], queue.Queue]] = []
        self._handlers: list[Callable[[object], None]] = []
        #: which decoded messages are the autopilot's (and addressed to us); set by telemetry
        self.accept: Callable[[object], bool] = lambda msg: True
        self._idle: list[Callable[[float], None]] = []
        self._on_lost: list[Callable[[str], None]] = []
        self._on_open: list[Callable[[], None]] = []
        self._pipe: _Pipe | None = None
        self._mav: mavlink.MAVLink | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._boot = time.monotonic()
        self.heartbeats_paused = False  #: tests: stop the GCS heartbeat as a dead daemon would
        self.bad_messages = 0  #: undecodable MAVLink frames seen (counted, dropped)
        self.signature_rejects = 0  #: frames dropped for a missing or wrong signature

    # ---------------------------------------------------------------- hooks for the services
    def on_message(self, handler: Callable[[object], None]) -> None:
        """`handler(msg)` in the reader thread for every message `accept` lets through."""
        self._handlers.append(handler)

    def on_idle(self, check: Callable[[float], None]) -> None:
        """`check(monotonic_now)` after every read (at least every 0.1 s)."""
        self._idle.append(check)

    def on_lost(self, callback: Callable[[str], None]) -> None:
        self._on_lost.append(callback)

    def on_open(self, callback: Callable[[], None]) -> None:
        self._on_open.append(callback)

    # ---------------------------------------------------------------- lifecycle
    def open(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        try:
            self._connect()
        except OSError as exc:  # not fatal: the reader keeps trying
            log.warning("autopilot %s: cannot open yet (%s); retrying", self.address, exc)
        self._thread = threading.Thread(target=self._run, name=f"autopilot {self.address}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.drop()

    @property
    def is_open(self) -> bool:
        return self._pipe is not None

    def drop(self) -> None:
        """Close the pipe (the reader reopens TCP/serial links after `reconnect_delay`)."""
        with self._send_lock:
            pipe, self._pipe, self._mav = self._pipe, None, None
        if pipe is not None:
            with contextlib.suppress(OSError):
                pipe.close()

    # ---------------------------------------------------------------- sending
    def ticket(self) -> Ticket:
        return Ticket(self._send_lock)

    def send(self, method: str, *args, ticket: Ticket | None = None) -> None:
        """Call the dialect's `<method>` (e.g. "command_long_send") on the link."""
        with self._send_lock:
            if ticket is not None and ticket.cancelled:
                raise Cancelled(f"{method.removesuffix('_send')} not sent: its task was cancelled")
            if self._mav is None:
                raise LinkDown(f"no link to the autopilot at {self.address}")
            try:
                getattr(self._mav, method)(*args)
            except OSError as exc:
                raise LinkDown(f"sending to {self.address} failed: {exc}") from exc

    def time_boot_ms(self) -> int:
        return int((time.monotonic() - self._boot) * 1000) & 0xFFFFFFFF

    @contextlib.contextmanager
    def subscribe(self, types: set[str]):
        """A queue that receives every message of `types` while the block runs."""
        inbox: queue.Queue = queue.Queue()
        entry = (frozenset(types), inbox)
        with self._subs_lock:
            self._subscriptions.append(entry)
        try:
            yield inbox
        finally:
            with self._subs_lock:
                self._subscriptions.remove(entry)

    # ---------------------------------------------------------------- the reader
    def _connect(self) -> None:
        pipe = self._factory()
        m = mavlink.MAVLink(pipe, srcSystem=self.source_system, srcComponent=self.source_component)
        m.robust_parsing = True
        if self.signing_key is not None:
            m.signing.secret_key = self.signing_key
            m.signing.sign_outgoing = True
            m.signing.link_id = 0
            m.signing.timestamp = int((time.time() - _SIGNING_EPOCH) * 1e5)
        with self._send_lock:
            self._pipe, self._mav = pipe, m
        log.info("autopilot link %s open%s", self.address, " (signed)" if self.signing_key else "")
        for callback in self._on_open:
            callback()

    def _run(self) -> None:
        next_heartbeat = 0.0
        next_attempt = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            pipe = self._pipe
            if pipe is None:
                if now < next_attempt:
                    self._stop.wait(min(0.1, next_attempt - now))
                    self._idle_checks(time.monotonic())
                    continue
                try:
                    self._connect()
                    next_heartbeat = 0.0
                except OSError as exc:
                    log.debug("autopilot %s: reopen failed: %s", self.address, exc)
                    next_attempt = now + self.reconnect_delay
                continue
            if now >= next_heartbeat:
                next_heartbeat = now + self.heartbeat_interval
                if not self.heartbeats_paused:
                    with contextlib.suppress(LinkDown):
                        self.send("heartbeat_send", mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID,
                                  0, 0, mav.MAV_STATE_ACTIVE)
            try:
                data = pipe.read(min(0.1, max(0.0, next_heartbeat - now)))
            except (OSError, EOFError, ValueError) as exc:
                log.warning("autopilot %s: link error: %s", self.address, exc)
                self.drop()
                for callback in self._on_lost:
                    callback(str(exc))
                next_attempt = now + self.reconnect_delay
                continue
            if data:
                self.feed(data)
            self._idle_checks(time.monotonic())

    def _idle_checks(self, now: float) -> None:
        for check in self._idle:
            check(now)

    def feed(self, data: bytes) -> None:
        """Decode `data` and hand each message to the services."""
        m = self._mav
        if m is None:
            return
        rejects = m.signing.reject_count + m.signing.badsig_count
        try:
            msgs = m.parse_buffer(data) or []
        except mavlink.MAVError as exc:
            msgs = []
            if "signature" in str(exc).lower():
                self.signature_rejects += 1
            else:
                self.bad_messages += 1
            log.debug("bad MAVLink data: %s", exc)
        if m.signing.reject_count + m.signing.badsig_count > rejects:
            self.signature_rejects = max(self.signature_rejects,
                                         m.signing.reject_count + m.signing.badsig_count)
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                if "signature" in str(getattr(msg, "reason", "")).lower():
                    self.signature_rejects += 1
                else:
                    self.bad_messages += 1
                continue
            if not self.accept(msg):
                continue
            for handler in self._handlers:
                try:
                    handler(msg)
                except Exception:  # noqa: BLE001 - a service's bug must not kill the link
                    log.exception("autopilot message handler failed on %s", msg.get_type())
            kind = msg.get_type()
            with self._subs_lock:
                inboxes = [q for types, q in self._subscriptions if kind in types]
            for inbox in inboxes:
                inbox.put(msg)
