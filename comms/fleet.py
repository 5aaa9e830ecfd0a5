"""The ground station's side of the order flow, as a small API for the CLI and for scripts.

    async with fleet_client("demo", credentials, ZenohSettings(connect=("tcp/127.0.0.1:7447",))) as fleet:
        outcome = await fleet.send_order(3, [(40.0, 12.5)])
        states = await fleet.collect_states(2.0)

or, without asyncio, `goto(...)` and `status(...)`. The ground station signs as itself
(`comms.auth.Credentials`: its own Ed25519 key, and the roster it checks others against): an
order is signed by the ground station, which only a ground station of the roster can sign,
and vehicle v's answers, progress and states must be signed by v itself (bench mode: a
shared secret, `Credentials.from_secret`). An order is split into parts
(`comms.codec.split_order`), each part signed and sent as a request to the vehicle's order
key expression; the vehicle answers every part with a signed OrderAck, or refuses with a signed
OrderRefusal, or (for a frame it could not authenticate) with an error reply naming why.
After the final ack the client follows the vehicle's OrderProgress until the order arrives,
fails or is aborted, or until `arrive_timeout`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import secrets
import time
from collections import Counter
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import asdict, dataclass

from comms import codec
from comms.auth import Credentials, Verifier
from comms.clock import FleetClock, WallClock, wait_event
from comms.codec import Frame, RejectReason, Rejection
from comms.drops import Drops
from comms.messages import (
    OrderAck, OrderProgress, OrderRefusal, ProgressStatus, RelocationOrder, ValidityReport, VehicleState,
)
from comms.transport import FleetKeys, Reply, Transport, TransportError
from comms.zenoh_transport import ZenohSettings, ZenohTransport

log = logging.getLogger(__name__)

#: default sender id of a ground station
GROUND_STATION_ID = 0xFF00

#: outcome statuses: the order's fate as far as the ground station knows it
STATUSES = ("arrived", "accepted", "refused", "aborted", "failed", "stalled", "timed_out", "blocked",
            "dropped", "no_reply", "timeout")


@dataclass(frozen=True)
class OrderOutcome:
    """What became of one order.

    `status` is one of STATUSES: `arrived` (the vehicle reported arrival), `accepted` (acked,
    not waited for), `refused` (the vehicle refused; `reason` is the RefusalReason name in
    lower case and `index` the waypoint or leg), `aborted` / `failed` / `stalled` / `timed_out` /
    `blocked` (reported by the vehicle after accepting; see `comms.messages.ProgressStatus`),
    `dropped` (the vehicle could not authenticate the frame; `reason` is
    its rejection, e.g. "bad signature"), `no_reply` (nobody answered on the vehicle's order key),
    `timeout` (accepted but no arrival within the wait).
    """

    vehicle_id: int
    order_id: int
    status: str
    reason: str | None = None
    index: int | None = None
    reached: int = 0
    total: int = 0
    remaining_m: float | None = None
    elapsed_s: float = 0.0
    state: VehicleState | None = None

    def to_json(self) -> dict:
        out = asdict(self)
        out["state"] = state_json(self.state) if self.state is not None else None
        return out


def state_json(state: VehicleState) -> dict:
    """A vehicle state as JSON-ready values (mode by name, links as a list of names)."""
    out = asdict(state)
    out["mode"] = state.mode.name
    out["links"] = sorted(link.name.lower() for link in type(state.links) if link and link in state.links)
    out["seen_vehicles"] = list(state.seen_vehicles)
    out["seen_units"] = list(state.seen_units)
    return out


class FleetClient:
    """Sends signed orders and watches the fleet through an open `Transport`.

    `credentials` are the ground station's (`comms.auth.Credentials`); bytes stand for the
    fleet master key of bench mode, with `sender` the id to sign as. `drops` counts every
    frame dropped, by reason.
    """

    def __init__(self, transport: Transport, keys: FleetKeys, credentials: Credentials | bytes,
                 sender: int = GROUND_STATION_ID, window_ms: int = 30_000, drops: Drops | None = None,
                 clock: FleetClock | None = None) -> None:
        self.transport = transport
        #: the fleet's clock (`comms.clock`): frame stamps and order expiries
        self.clock = clock or WallClock()
        self.keys = keys
        if not isinstance(credentials, Credentials):
            credentials = Credentials.from_secret(credentials, sender)
        self.credentials = credentials
        self.sender = credentials.member_id
        self._window_ms = window_ms
        self._signer = credentials.signer(self.clock.stamp_ms)
        self._replies: dict[int, Verifier] = {}
        self.drops = drops if drops is not None else Drops()
        #: the frames sent for the last order (tests replay them)
        self.last_frames: list[bytes] = []

    def signer(self, vehicle_id: int | None = None):
        """Seals orders (the ground station's own signature, whichever vehicle they are for)."""
        return self._signer

    def reply_verifier(self, vehicle_id: int) -> Verifier:
        if vehicle_id not in self._replies:
            self._replies[vehicle_id] = self.new_verifier("reply")
        return self._replies[vehicle_id]

    def new_verifier(self, stream: str = "") -> Verifier:
        """A verifier for one stream (concurrent subscriptions that receive the same frame must
        not take each other's copy for a replay), counting into `drops`."""
        return self.credentials.verifier(window_ms=self._window_ms, drops=self.drops, stream=stream,
                                        clock=self.clock.stamp_ms)

    async def send_order(self, vehicle_id: int, waypoints: Sequence[tuple[float, float]], *,
                         expiry_s: float = 30.0, reply_timeout: float = 15.0, wait: bool = True,
                         arrive_timeout: float = 300.0, order_id: int | None = None, state_wait: float = 1.5,
                         on_progress: Callable[[OrderProgress], None] | None = None) -> OrderOutcome:
        """Send an order and await its outcome (arrival when `wait`, else the final ack).

        The outcome's `state` is the vehicle's latest state; after an order's end the client
        waits up to `state_wait` seconds for a state sent after it.
        """
        t0 = time.monotonic()
        order = RelocationOrder(order_id if order_id is not None else secrets.randbits(32) | 1,
                                vehicle_id, tuple((float(x), float(y)) for x, y in waypoints),
                                self.clock.stamp_ms() + int(expiry_s * 1000))
        progress: asyncio.Queue[OrderProgress] = asyncio.Queue()
        last_state: list[VehicleState] = []
        fresh = asyncio.Event()  # a state arrived since it was last cleared
        progress_check = self.new_verifier("progress")
        state_check = self.new_verifier("state")

        def progress_frame(frame: Frame, key: str) -> None:
            # the verifier has checked that the sender speaks for itself (vehicle_id == sender)
            if frame.sender == vehicle_id and frame.message.order_id == order.order_id:
                progress.put_nowait(frame.message)

        def state_frame(frame: Frame, key: str) -> None:
            if frame.sender == vehicle_id:
                last_state[:] = [frame.message]
                fresh.set()

        subs = [progress_check.subscribe(self.transport, self.keys.progress(vehicle_id), progress_frame, OrderProgress),
                state_check.subscribe(self.transport, self.keys.state(vehicle_id), state_frame, VehicleState)]
        try:
            outcome = await self._deliver(order, reply_timeout)
            if outcome is None and not wait:
                outcome = OrderOutcome(vehicle_id, order.order_id, "accepted", total=len(order.waypoints))
            if outcome is None:
                outcome = await self._follow(order, progress, arrive_timeout, on_progress)
                outcome = _with(outcome, elapsed_s=time.monotonic() - t0)
                # report where the vehicle is after the end, not the state just before it
                fresh.clear()
                await wait_event(fresh, state_wait)
        finally:
            for sub in subs:
                sub.close()
        elapsed = outcome.elapsed_s or time.monotonic() - t0
        return _with(outcome, elapsed_s=elapsed, state=last_state[0] if last_state else None)

    async def _deliver(self, order: RelocationOrder, reply_timeout: float) -> OrderOutcome | None:
        """Send every part; None once the order is acked complete, else the outcome."""
        self.last_frames = []

        def done(status: str, **fields) -> OrderOutcome:
            return OrderOutcome(order.vehicle_id, order.order_id, status, total=len(order.waypoints), **fields)

        for part in codec.split_order(order):
            reply = await self._ask(order.vehicle_id, lambda: self._signer.seal(part),
                                    reply_timeout)
            if reply is None:
                return done("no_reply")
            if not reply.ok and reply.payload == b"Timeout":  # zenoh's own: the handler took too long
                return done("no_reply", reason="the vehicle did not answer in time")
            if not reply.ok:
                return done("dropped", reason=reply.payload.decode("utf-8", "replace"))
            frame = self.reply_verifier(order.vehicle_id).decode(reply.payload)
            if not isinstance(frame, Rejection) and frame.sender != order.vehicle_id:
                frame = Rejection(RejectReason.NOT_PERMITTED, f"answered by {frame.sender}")
            msg = None if isinstance(frame, Rejection) else frame.message
            if isinstance(msg, OrderRefusal) and msg.order_id == order.order_id:
                return done("refused", reason=msg.reason.name.lower(), index=msg.index)
            if not (isinstance(msg, OrderAck) and msg.order_id == order.order_id):
                reason = frame.reason.value if isinstance(frame, Rejection) else "unexpected reply"
                return done("dropped", reason=f"reply: {reason}")
            if msg.complete:
                return None
        return done("dropped", reason="no final ack")

    async def _ask(self, vehicle_id: int, seal: Callable[[], bytes], timeout: float) -> Reply | None:
        """One reply to a freshly sealed frame, retrying while nobody is listening yet."""
        deadline = time.monotonic() + timeout
        while True:
            frame = seal()
            self.last_frames.append(frame)
            left = deadline - time.monotonic()
            try:
                replies = await self.transport.request(self.keys.order(vehicle_id), frame, max(left, 0.05))
            except TransportError as exc:
                log.warning("%s", exc)
                replies = []
            if replies:
                return replies[0]
            if time.monotonic() + 0.1 > deadline:
                return None
            # the vehicle's queryable may not have reached us yet: send a new frame shortly
            self.last_frames.pop()
            await asyncio.sleep(0.1)

    async def _follow(self, order: RelocationOrder, progress: asyncio.Queue, timeout: float,
                      on_progress: Callable[[OrderProgress], None] | None) -> OrderOutcome:
        last: OrderProgress | None = None
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return _from_progress(order, last, "timeout")
            try:
                msg = await asyncio.wait_for(progress.get(), left)
            except asyncio.TimeoutError:
                continue
            last = msg
            if on_progress is not None:
                on_progress(msg)
            if msg.status != ProgressStatus.EN_ROUTE:
                return _from_progress(order, msg, msg.status.name.lower())

    async def send_raw(self, vehicle_id: int, frame: bytes, timeout: float = 2.0) -> list[Reply]:
        """Send an already sealed frame to a vehicle's order key (e.g. to test replay protection)."""
        return await self.transport.request(self.keys.order(vehicle_id), frame, timeout)

    async def collect_states(self, duration: float,
                             on_state: Callable[[VehicleState], None] | None = None, *,
                             on_report: Callable[[ValidityReport], None] | None = None,
                             drops: Counter | None = None) -> dict[int, VehicleState]:
        """The latest authenticated state of every vehicle heard within `duration` seconds.

        With `on_report`, also every authenticated `ValidityReport` a vehicle published on
        its own report key (`FleetKeys.validity_report`) for a round it initiated. Frames that
        fail to authenticate, or in which a vehicle speaks for another, are dropped and
        counted in `drops` by stream and reason.
        """
        states: dict[int, VehicleState] = {}
        drops = Counter() if drops is None else drops
        # one verifier per stream: both streams' frames come from the same senders
        counted = Drops()
        state_check = self.credentials.verifier(window_ms=self._window_ms, drops=counted, stream="state")
        report_check = self.credentials.verifier(window_ms=self._window_ms, drops=counted, stream="report")

        def on_state_frame(frame: Frame, key: str) -> None:
            # the verifier has checked that a vehicle speaks only for itself
            states[frame.sender] = frame.message
            if on_state is not None:
                on_state(frame.message)

        def on_report_frame(frame: Frame, key: str) -> None:
            if key != self.keys.validity_report(frame.sender):
                counted.count("report: not its initiator's own")  # only an initiator speaks for its round
                return
            on_report(frame.message)

        subs = [state_check.subscribe(self.transport, self.keys.state("*"), on_state_frame, VehicleState)]
        if on_report is not None:
            subs.append(report_check.subscribe(self.transport, self.keys.validity_report(), on_report_frame,
                                               ValidityReport))
        try:
            await asyncio.sleep(duration)
        finally:
            for sub in subs:
                sub.close()
            drops.update(counted.totals)
            self.drops.totals.update(counted.totals)
        return states


def _from_progress(order: RelocationOrder, msg: OrderProgress | None, status: str) -> OrderOutcome:
    if msg is None:
        return OrderOutcome(order.vehicle_id, order.order_id, status, total=len(order.waypoints))
    return OrderOutcome(order.vehicle_id, order.order_id, status, reached=msg.reached, total=msg.total,
                        remaining_m=msg.remaining_m if math.isfinite(msg.remaining_m) else None)


def _with(outcome: OrderOutcome, **changes) -> OrderOutcome:
    return OrderOutcome(**{**outcome.__dict__, **changes})


@contextlib.asynccontextmanager
async def fleet_client(fleet: str, credentials: Credentials | bytes, settings: ZenohSettings,
                       sender: int = GROUND_STATION_ID, connect_timeout: float = 5.0,
                       clock: FleetClock | None = None) -> AsyncIterator[FleetClient]:
    """An open FleetClient over Zenoh (stamping with `clock`, the wall's by default); waits up
    to `connect_timeout` s for a first peer."""
    transport = ZenohTransport(settings)
    async with transport:
        deadline = time.monotonic() + connect_timeout
        while not transport.connected() and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        yield FleetClient(transport, FleetKeys(fleet), credentials, sender, clock=clock)


def goto(vehicle_id: int, waypoints: Sequence[tuple[float, float]], *, fleet: str, key: Credentials | bytes,
         settings: ZenohSettings, sender: int = GROUND_STATION_ID, **kwargs) -> OrderOutcome:
    """Blocking `FleetClient.send_order` over a fresh Zenoh session."""
    async def run() -> OrderOutcome:
        async with fleet_client(fleet, key, settings, sender) as client:
            return await client.send_order(vehicle_id, waypoints, **kwargs)
    return asyncio.run(run())


def status(*, fleet: str, key: Credentials | bytes, settings: ZenohSettings, duration: float = 2.0,
           sender: int = GROUND_STATION_ID) -> dict[int, VehicleState]:
    """Blocking `FleetClient.collect_states` over a fresh Zenoh session."""
    async def run() -> dict[int, VehicleState]:
        async with fleet_client(fleet, key, settings, sender) as client:
            return await client.collect_states(duration)
    return asyncio.run(run())
