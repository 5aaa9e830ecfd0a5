"""`comms.transport.Transport` over Eclipse Zenoh 1.x.

Configuration is explicit: the session listens exactly on `listen` (an empty list means it
listens nowhere; Zenoh's own default would be every interface) and connects to `connect`,
retrying in the background while a peer is away. Multicast scouting is off, so nothing is
discovered or announced on the LAN; peers learn of each other only through the sessions
they open (gossip over those). Key expressions are those of `comms.transport.FleetKeys`:

    sightlink/@v1/<fleet>/vehicle/<id>/state | order | progress
    sightlink/@v1/<fleet>/unit/<id>/beacon

TLS with mutual authentication: with a `TlsSettings` (a CA certificate, this node's
certificate and private key, PEM files) every `tls/...` endpoint authenticates both ends
against the CA, so only nodes holding a certificate the fleet's CA signed can join; plain
`tcp/...` endpoints are refused in that case, so a configuration cannot fall back to them by
mistake. Zenoh reads the files itself when the session opens.

Zenoh calls back from its own threads; every callback is handed to the asyncio loop that
opened the transport (`call_soon_threadsafe`), and a query is answered from that loop once
its handler finishes, then finalised, so a requester waits only as long as the handler runs.
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass

import zenoh

from comms.transport import Callback, Closeable, Handler, Reply, Transport, TransportError
from planning.errors import SightlinkError

log = logging.getLogger(__name__)

_ENDPOINT = re.compile(r"(tcp|udp|tls|quic|ws)/(\[[0-9A-Fa-f:.]+\]|[^\s/:\[\]]+):\d{1,5}(#\S*)?|unixsock-stream/\S+")


@dataclass(frozen=True)
class TlsSettings:
    """PEM files for TLS with mutual authentication: the fleet's CA, and this node's
    certificate and private key (used both to listen and to connect)."""

    ca_certificate: str
    certificate: str
    private_key: str
    verify_name: bool = True

    def __post_init__(self) -> None:
        from planning.inputs import read_bytes

        for what, path in (("TLS CA certificate", self.ca_certificate), ("TLS certificate", self.certificate),
                           ("TLS private key", self.private_key)):
            read_bytes(path, what=what, max_bytes=1 << 20)  # a regular file that exists, now
        import os
        if os.stat(self.private_key).st_mode & 0o077:
            raise SightlinkError(f"TLS private key {self.private_key}: readable by group or others; "
                                 f"chmod 600 it")


@dataclass(frozen=True)
class ZenohSettings:
    """Where a session listens and what it connects to (Zenoh endpoint strings, e.g.
    `tcp/127.0.0.1:7447`). `mode` is "peer" or "client"; `tls` turns on mutual TLS."""

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    mode: str = "peer"
    tls: TlsSettings | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client"):
            raise SightlinkError(f"zenoh mode must be 'peer' or 'client', got {self.mode!r}")
        for endpoint in (*self.listen, *self.connect):
            if not _ENDPOINT.fullmatch(endpoint):
                raise SightlinkError(f"not a zenoh endpoint (like tcp/127.0.0.1:7447): {endpoint!r}")
        if self.mode == "client" and self.listen:
            raise SightlinkError("a zenoh client cannot listen; use mode 'peer'")
        if not self.listen and not self.connect:
            raise SightlinkError("zenoh needs at least one listen or connect endpoint")
        if self.tls is not None:
            plain = [e for e in (*self.listen, *self.connect) if not e.startswith("tls/")]
            if plain:
                raise SightlinkError(f"with TLS configured every zenoh endpoint must be tls/..., "
                                     f"got {plain[0]!r}")

    def config(self) -> zenoh.Config:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        if self.mode == "peer":
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.tls is not None:
            t = self.tls
            for key, value in (("root_ca_certificate", t.ca_certificate), ("listen_certificate", t.certificate),
                               ("listen_private_key", t.private_key), ("connect_certificate", t.certificate),
                               ("connect_private_key", t.private_key)):
                conf.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
            conf.insert_json5("transport/link/tls/enable_mtls", "true")
            conf.insert_json5("transport/link/tls/verify_name_on_connect", json.dumps(t.verify_name))
        return conf


def endpoints(values: Sequence[str] | str | None) -> tuple[str, ...]:
    """Endpoints from a list or a comma-separated string; `127.0.0.1:7447` means tcp."""
    if values is None:
        return ()
    if isinstance(values, str):
        values = [v for v in values.split(",") if v.strip()]
    return tuple(v.strip() if "/" in v else f"tcp/{v.strip()}" for v in values)


class _Declared(Closeable):
    def __init__(self, entity) -> None:
        self._entity = entity

    def close(self) -> None:
        if self._entity is not None:
            try:
                self._entity.undeclare()
            except zenoh.ZError:  # session already closed
                pass
            self._entity = None


class ZenohTransport(Transport):
    """A Zenoh session bound to the running asyncio loop."""

    def __init__(self, settings: ZenohSettings) -> None:
        self.settings = settings
        self._session: zenoh.Session | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared: list[_Declared] = []

    async def open(self) -> None:
        self._loop = asyncio.get_running_loop()
        try:
            self._session = await asyncio.to_thread(zenoh.open, self.settings.config())
        except zenoh.ZError as exc:
            raise TransportError(f"cannot open zenoh session: {exc}") from exc
        log.info("zenoh session %s listen=%s connect=%s", self._session.zid(),
                 list(self.settings.listen), list(self.settings.connect))

    async def close(self) -> None:
        for entity in self._declared:
            entity.close()
        self._declared.clear()
        self._publishers.clear()
        session, self._session = self._session, None
        if session is not None:
            await asyncio.to_thread(session.close)

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise TransportError("zenoh transport is not open")
        return self._session

    async def publish(self, key: str, payload: bytes) -> None:
        publisher = self._publishers.get(key)
        try:
            if publisher is None:
                publisher = self._publishers[key] = self.session.declare_publisher(key)
            publisher.put(payload)
        except zenoh.ZError as exc:
            self._publishers.pop(key, None)
            raise TransportError(f"publish on {key}: {exc}") from exc

    def subscribe(self, key: str, callback: Callback) -> Closeable:
        loop = self._loop

        def on_sample(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            name = str(sample.key_expr)
            _call_in(loop, callback, name, data)

        return self._keep(self.session.declare_subscriber(key, on_sample))

    def serve(self, key: str, handler: Handler) -> Closeable:
        loop = self._loop

        async def answer(query: zenoh.Query, name: str, data: bytes) -> None:
            try:
                reply = await handler(name, data)
                if reply is not None and reply.ok:
                    query.reply(query.key_expr, reply.payload)
                elif reply is not None:
                    query.reply_err(reply.payload)
            except Exception:  # noqa: BLE001 - a handler bug must not kill the queryable
                log.exception("request handler for %s failed", name)
            finally:
                query.drop()

        def on_query(query: zenoh.Query) -> None:
            data = query.payload.to_bytes() if query.payload is not None else b""
            try:
                asyncio.run_coroutine_threadsafe(answer(query, str(query.key_expr), data), loop)
            except RuntimeError:  # loop closed while shutting down
                query.drop()

        return self._keep(self.session.declare_queryable(key, on_query))

    async def request(self, key: str, payload: bytes, timeout: float) -> list[Reply]:
        session = self.session

        def ask() -> list[Reply]:
            out = []
            for reply in session.get(key, payload=payload, timeout=timeout):
                if reply.ok is not None:
                    out.append(Reply(reply.ok.payload.to_bytes(), True))
                else:
                    out.append(Reply(reply.err.payload.to_bytes(), False))
            return out

        try:
            return await asyncio.to_thread(ask)
        except zenoh.ZError as exc:
            raise TransportError(f"request on {key}: {exc}") from exc

    def connected(self) -> bool:
        if self._session is None:
            return False
        info = self._session.info
        return bool(info.peers_zid() or info.routers_zid())

    def _keep(self, entity) -> Closeable:
        handle = _Declared(entity)
        self._declared.append(handle)
        return handle


def _call_in(loop: asyncio.AbstractEventLoop | None, callback: Callback, key: str, data: bytes) -> None:
    if loop is None or loop.is_closed():
        return
    try:
        loop.call_soon_threadsafe(callback, key, data)
    except RuntimeError:  # loop closed between the check and the call
        pass
