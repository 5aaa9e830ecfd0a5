"""The simulator's MAVLink endpoints and its main loop.

It listens on loopback only: TCP (several clients at once, or one at a time with
`one_client`, as SITL's serial ports), UDP (clients learned from what they send), or TCP
sockets inherited already listening. Each client has its own parser; a reply goes to the
client that asked, telemetry to all. `run` serves and steps the simulation until `stop`.
O(clients) per message sent to all.
"""

from __future__ import annotations

import contextlib
import ipaddress
import selectors
import socket
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from planning.errors import SightlinkError
from sim import ardupilot as ap
from sim.vehicle.common import INITIALISING, MISSION_MESSAGES, log


class _Client:
    """One peer: a TCP connection or a UDP address; each has its own parser."""

    def __init__(self, name: str, sock: socket.socket, addr=None):
        self.name = name
        self.sock = sock
        self.addr = addr  # UDP peer address; None for TCP
        self.listener: socket.socket | None = None  # the TCP port it holds (--one-client)
        self.parser = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
        self.parser.robust_parsing = True
        self.last_seen = time.monotonic()
        self.parser_src = (255, 0)  # (system, component) of the ground station, once heard
        self.rates = dict(ap.DEFAULT_RATES)  # Hz per streamed message, as ArduPilot per channel
        self.next_at: dict[str, float] = {}

    def send(self, buf: bytes) -> bool:
        try:
            if self.addr is None:
                self.sock.send(buf)  # non-blocking: a stalled client loses telemetry
            else:
                self.sock.sendto(buf, self.addr)
            return True
        except (BlockingIOError, InterruptedError):
            return True
        except OSError:
            return False


class Endpoints:
    """Listeners, clients, the main loop, and sending to one client or to all. (A room of `sim.vehicle.RoverSim`.)"""

    def listen(self, spec: str) -> str:
        """Open `tcp:127.0.0.1:PORT` or `udp:127.0.0.1:PORT` (port 0 = any); returns the bound address."""
        kind, _, rest = spec.partition(":")
        host, _, port_text = rest.rpartition(":")
        # ASCII digits only: str.isdigit() also takes "²", which int() refuses
        if kind not in ("tcp", "udp") or not (port_text.isascii() and port_text.isdigit()) or int(port_text) > 65535:
            raise SightlinkError(f"--listen must be tcp:127.0.0.1:PORT or udp:127.0.0.1:PORT, got {spec!r}")
        try:
            loopback = ipaddress.ip_address(host).is_loopback
        except ValueError:
            loopback = False
        if not loopback:
            raise SightlinkError(f"the simulator listens on a loopback address only, got {host!r}")
        if kind == "tcp":
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind((host, int(port_text)))
            except OSError as exc:
                raise SightlinkError(f"cannot listen on {spec}: {exc.strerror}") from None
            sock.listen(8)
        else:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.bind((host, int(port_text)))
            except OSError as exc:
                raise SightlinkError(f"cannot listen on {spec}: {exc.strerror}") from None
        return self._serve(kind, sock)

    def listen_fd(self, fd: int) -> str:
        """Serve an inherited TCP listening socket (a test harness holds its port across restarts)."""
        try:
            sock = socket.socket(fileno=fd)
        except OSError as exc:
            raise SightlinkError(f"--listen-fd {fd}: {exc.strerror}") from None
        if sock.type != socket.SOCK_STREAM or not ipaddress.ip_address(sock.getsockname()[0]).is_loopback:
            raise SightlinkError(f"--listen-fd {fd} must be a TCP socket listening on loopback")
        return self._serve("tcp", sock)

    def _serve(self, kind: str, sock: socket.socket) -> str:
        sock.setblocking(False)
        self.sel.register(sock, selectors.EVENT_READ, (kind, None))
        self.listeners.append((kind, sock))
        h, p = sock.getsockname()[:2]
        return f"{kind}:{h}:{p}"

    def stop(self, *_args) -> None:
        self._running = False

    def close(self) -> None:
        for client in list(self.clients):
            if client.addr is None:
                self._drop_client(client)
        for _, sock in self.listeners:
            with contextlib.suppress(KeyError, ValueError):
                self.sel.unregister(sock)  # (not watched while its one client is served)
            sock.close()
        self.listeners.clear()
        self.sel.close()

    def run(self, tick: float = 0.02) -> None:
        """Serve and simulate until `stop()`."""
        last = time.monotonic()
        next_hb = 0.0
        while self._running:
            for key, events in self.sel.select(timeout=tick):
                self._on_readable(key.fileobj, key.data)
            now = time.monotonic()
            # a stall (debugger, overloaded machine) must not teleport the vehicle
            self._simulate(min(now - last, 0.25) * self.speedup)
            last = now
            # rates are in simulated time, as ArduPilot SITL's (its clock is the simulation's)
            if self._heartbeat_now or self.sim_time >= next_hb:
                self._heartbeat_now = False
                next_hb = self.sim_time + 1.0
                self._send_hb()
            self._send_streams(self.sim_time)
            self._expire_udp(now)
            self._upload_watchdog(now)

    def _on_readable(self, sock: socket.socket, data) -> None:
        kind, client = data
        if kind == "tcp" and client is None:
            try:
                conn, addr = sock.accept()
            except OSError:
                return
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            client = _Client(f"tcp {addr[0]}:{addr[1]}", conn)
            if self.one_client:
                # ardurover accepts no one else on a serial port while it has a client
                # (UARTDriver::_check_connection); the next waits in the listen backlog
                self.sel.unregister(sock)
                client.listener = sock
            self._apply_signing(client.parser)
            self.clients.append(client)
            self.sel.register(conn, selectors.EVENT_READ, ("tcpc", client))
            log.info("client %s connected", client.name)
            self._send_hb()
            return
        if kind == "tcpc":
            try:
                buf = sock.recv(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                buf = b""
            if not buf:
                self._drop_client(client)
                return
            self._feed(client, buf)
            return
        # UDP datagram: find or make the client for its source address
        try:
            buf, addr = sock.recvfrom(65535)
        except OSError:
            return
        client = next((c for c in self.clients if c.addr == addr and c.sock is sock), None)
        if client is None:
            client = _Client(f"udp {addr[0]}:{addr[1]}", sock, addr)
            self._apply_signing(client.parser)
            self.clients.append(client)
            log.info("client %s seen", client.name)
        client.last_seen = time.monotonic()
        self._feed(client, buf)

    def _drop_client(self, client: _Client) -> None:
        log.info("client %s gone", client.name)
        if client in self.clients:
            self.clients.remove(client)
        if client.addr is None:
            try:
                self.sel.unregister(client.sock)
            except (KeyError, ValueError):
                pass
            client.sock.close()
            if client.listener is not None and any(s is client.listener for _, s in self.listeners):
                self.sel.register(client.listener, selectors.EVENT_READ, ("tcp", None))
                client.listener = None
        if self._rx is not None and self._rx["client"] is client:
            self._rx = None

    def _expire_udp(self, now: float) -> None:
        for client in [c for c in self.clients if c.addr is not None and now - c.last_seen > 10.0]:
            self.clients.remove(client)

    def _feed(self, client: _Client, buf: bytes) -> None:
        try:
            msgs = client.parser.parse_buffer(buf) or []
        except mavlink.MAVError as exc:
            log.debug("bad data from %s: %s", client.name, exc)
            return
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                continue
            if getattr(msg, "target_system", 0) not in (0, self.sysid):
                continue
            if msg.get_type() in MISSION_MESSAGES and self._lose():
                continue
            if self.mode == INITIALISING:
                # ArduPilot's main loop is not running yet: messages wait until it is
                self._pending.append((client, msg))
                continue
            self._dispatch(client, msg)

    def _dispatch(self, client: _Client, msg) -> None:
        try:
            self._handle(client, msg)
        except Exception as exc:  # one bad message must not stop the vehicle
            self.rejected += 1
            log.error("dropped a %s from %s: %r", msg.get_type(), client.name, exc)
            log.debug("details", exc_info=True)

    def _lose(self) -> bool:
        if self.drop_rate > 0 and self.rng.random() < self.drop_rate:
            self.dropped += 1
            return True
        return False

    def _pack(self, msg) -> bytes:
        buf = msg.pack(self.enc)
        self.enc.seq = (self.enc.seq + 1) % 256
        return buf

    def _broadcast(self, msg) -> None:
        buf = self._pack(msg)
        for client in list(self.clients):
            if not client.send(buf) and client.addr is None:
                self._drop_client(client)

    def _reply(self, client: _Client, msg) -> None:
        if msg.get_type() in MISSION_MESSAGES and self._lose():
            return
        if client in self.clients and not client.send(self._pack(msg)) and client.addr is None:
            self._drop_client(client)
