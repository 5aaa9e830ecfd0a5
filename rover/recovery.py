"""Local recovery on the rover: when a unit strays out of sight, one rover drives to bring it back.

Problem (dissertation §3.6, §3.8.2, Algorithm 5): a validity round reports units that no
vehicle sees. Every rover that can help bids the cost of a path into its exact goal region;
one is picked by a short auction over the transport, and it drives that path, checked like
any order. When no rover can help, the ground station is asked.

`LocalRecovery` wires the pure pieces to the daemon:

- validity decisions (this rover's own rounds and the reports heard from other initiators)
  go through `comms.auction.disconnection` into the `comms.auction.AuctionNode`, once the
  rover has had time to hear the fleet (`settle_s` after its start and after the first state
  of every vehicle of its roster: while a rover is still starting, its neighbours would see a
  split or missing units that nobody has lost) and only for units whose position was first
  heard at least `settle_s` ago. A round that leaves out a vehicle still heard (its answer was
  late or lost) misses the units only that vehicle sees: from such a round, only the units
  that the picture too shows out of every vehicle's sight are auctioned. An auctioneer whose own picture, looked
  at again within the bidding window, shows the unit in sight withdraws the event (CANCELLED:
  nobody moves, the ground station is not asked);
- a `NeedBid` is answered by `planning.repair.repair_bid` in a worker thread, from the fleet's
  picture (`rover.network.FleetPicture`: the vehicles heard within `sensing.max_age_s` — a
  dead rover is no relay — and where every unit probably is: its last position, dead-reckoned
  along its last velocity once it has not been heard for `max_age_s`). With
  `recovery.path = "shortest"` (the default) the bid is the exact shortest path's length
  (`planning.repair.ShortestPaths`, built once): milliseconds of work that depend on nothing
  but the picture, so the auction's outcome is the same at any speed-up and on any load (a
  time-bounded RRT* was not: at 4x on a loaded machine it ran ~40 iterations a wall second,
  bids missed the window and auctions went to the ground station). With "car" it is a
  car-like RRT* path bounded by `recovery.plan_time_s` and the bidding deadline. A rover that
  is executing an order does not bid;
- a `Move` (this rover won) becomes a `RelocationOrder` of the shortest path's corners (the
  path planned with the arrival radius as clearance too, so stopping anywhere within that
  radius of a corner and driving straight on keeps the clearance), or of the car path's poses
  thinned to waypoints, handed to the daemon's order machine as if it had come signed from the ground
  station (`drive`): refused if any leg is not clear in the world grown by
  `orders.clearance_m`, with its deadline, stall and hold rules. The path is planned with
  the clearance grown by the chord's sag (spacing² / 8 R), so thinning it to straight legs
  cannot bring it closer to an obstacle than the order check allows, and it ends the
  arrival radius (`arrival_m`, the autopilot's WP_RADIUS) deep inside the goal region;
- the end of a winner's drive (its own, or another's state showing no order any more) ends
  the unit's quiet time after `recovery.hold_off_s` (`AuctionNode.drive_ended`); a winner
  whose states stop for `lost_s` (twice `sensing.max_age_s`, at least three states) is lost
  (`AuctionNode.vehicle_lost`): its unit is auctioned again by the next round that misses it;
- a rover whose vehicle executes an order that is not its own repair (the ground station's)
  neither bids nor accepts an award (`AuctionNode.engaged`): the ground station wins, an
  award never preempts its order, and its order replaces a repair drive;
- a split among the vehicles (a round's network leaves out a vehicle still heard within
  `lost_s`: alive, so not a dead rover; and the picture's positions agree) is auctioned as
  an event for `NO_UNIT`, before any unit (the units that only the other part sees are in
  sight all along): the bids are `repair_bid(..., unit=None)`, paths that rejoin the relay
  network;
- auction frames are signed by this rover (`comms.auth`: a rover may call and award only
  its own auctions, and the verifier drops the rest before the node hears it); those addressed to this rover arrive on
  `vehicle/<me>/auction`, calls and awards on `vehicle/*/auction_news`;
- on a radio whose links follow line of sight, an auctioneer reaches only its neighbours.
  So every rover passes on, over the radio (`vehicle/<me>/relay`), each auction frame it
  hears for the first time: calls, awards, and bids and answers for another auctioneer. It
  does so once per frame, and only while the frame is younger than an auction lasts
  (`bid_ms` + 2 `answer_ms`). A bid or an answer also goes out on the sender's own relay
  key, because a unicast to an auctioneer out of reach is heard by nobody. The frames
  stay their senders' own, signed by them; every copy after the first is dropped unread.
  The auction thus spans the whole relay network, as the validity rounds do;
- every decision is published as JSON signed by this rover on `vehicle/<me>/repair`
  (`comms.station.seal_json`; over Zenoh: too large for a radio frame) and logged: the
  auctioneer's result (`kind` awarded, unconfirmed, ground_station or cancelled, with the
  bids and the winner), and the winner's move (`kind` "move", with the path and, when the
  drive ends, its `outcome`: arrived, failed, stalled, timed_out, blocked, aborted or
  "refused: <reason>").

Complexity: one `repair_bid` (a feasible region and two shortest-path queries, or a
time-bounded RRT*) per event this rover hears; O(1) per auction frame; on a radio, each frame is sent at most once by every rover.
"""

from __future__ import annotations

import asyncio
import logging
import math
import queue
import secrets
import threading
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from comms.auction import NO_UNIT, AuctionNode, AuctionParams, Move, NeedBid, Outcome, Send, disconnection
from comms.auth import Extent, Signer
from comms.codec import TYPE_CODES, Frame, Rejection, peek_header
from comms.messages import (
    AuctionAnswer, AuctionAward, AuctionBid, AuctionCall, AwardKind, OrderProgress, OrderRefusal, ProgressStatus,
    RelocationOrder, ValidityReport, VehicleState,
)
from comms.multi_transport import Deduplicator, identity, part
from comms.protocol import Decision
from comms.station import seal_json
from comms.transport import Closeable, FleetKeys, Transport, TransportError
from comms.xbee_transport import XBeeTransport
from planning.anticipate import exit_time
from planning.errors import SightlinkError
from planning.network import check_network
from planning.repair import REASONS, Lookahead, RepairBid, ShortestPaths, repair_bid
from planning.world import World
from rover.config import RoverConfig
from rover.drops import Drops
from rover.network import FleetPicture

log = logging.getLogger(__name__)

__all__ = ["LocalRecovery", "thin_path"]

_AUCTION = (AuctionCall, AuctionBid, AuctionAward, AuctionAnswer)
_AUCTION_CODES = frozenset(TYPE_CODES[t] for t in _AUCTION)
#: pause before a bidder whose picture shows nothing to repair looks again
RECHECK_S = 0.3
#: a bid's planning ends this long (fleet seconds, plus wall seconds) before the bidding window closes
BID_MARGIN_S, BID_MARGIN_WALL_S = 0.15, 0.2
#: weight of a new drive-speed sample in the running estimate
SPEED_GAIN = 0.3
#: a vehicle of the roster not heard within this many settle times of the start is given up on
FORM_S = 4


def thin_path(poses: np.ndarray, spacing: float, most: int) -> list[tuple[float, float]]:
    """Waypoints along a sampled path: one every `spacing` metres of arc (more apart if `most`
    waypoints would not cover it), always ending at the path's end; the start is left out."""
    xy = np.asarray(poses, float)[:, :2]
    if len(xy) < 2:
        return []
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    length = arc[-1]
    if length <= 0:
        return []
    step = max(spacing, length / most)
    marks = np.arange(step, length, step)
    idx = np.searchsorted(arc, marks - 1e-9 * length)  # the first sample at or past each mark
    points = [tuple(map(float, xy[i])) for i in np.unique(idx)] + [tuple(map(float, xy[-1]))]
    if len(points) >= 2 and math.dist(points[-2], points[-1]) < 0.25 * step:
        points.pop(-2)  # no stub of a leg just before the end
    return points[:most]


class PlannerThread:
    """One daemon thread for the planner's blocking calls, in the order they come.

    Not the loop's default executor: a bid or a leg plan never waits behind (nor holds up) the
    autopilot's calls, which stop the vehicle, and a plan still running when the daemon stops
    never keeps the process from exiting (the executor's threads are joined at exit).
    """

    def __init__(self) -> None:
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None

    async def run(self, fn: Callable, *args):
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        if self._thread is None:
            self._thread = threading.Thread(target=self._work, name="planner", daemon=True)
            self._thread.start()
        self._queue.put((loop, future, fn, args))
        return await future

    def close(self) -> None:
        self._queue.put(None)

    def _work(self) -> None:
        while (item := self._queue.get()) is not None:
            loop, future, fn, args = item
            if future.cancelled():
                continue  # its caller is gone (a bidding window closed, the daemon stopping)
            try:
                result, error = fn(*args), None
            except BaseException as exc:  # noqa: BLE001 - handed to the caller, raised there
                result, error = None, exc
            try:
                loop.call_soon_threadsafe(_settle, future, result, error)
            except RuntimeError:  # the loop has closed: nobody waits for this answer
                return


def _settle(future: asyncio.Future, result, error: BaseException | None) -> None:
    if future.cancelled():
        return
    if error is not None:
        future.set_exception(error)
    else:
        future.set_result(result)


@dataclass
class _Move:
    event: tuple[int, int]
    unit: int
    order_id: int
    started: float
    decision: dict


class LocalRecovery:
    """One rover's local recovery (see the module docstring).

    `drive(order)` hands a self-issued order to the daemon and returns the machine's reply;
    `busy()` is True while the rover executes an order; `pose()` gives (x, y, yaw radians) or None.
    """

    def __init__(self, config: RoverConfig, world: World, transport: Transport, picture: FleetPicture,
                 pose: Callable[[], tuple[float, float, float] | None],
                 drive: Callable[[RelocationOrder], "asyncio.Future | object"],
                 busy: Callable[[], bool], drops: Drops, signer: Signer | None = None) -> None:
        if config.roster is None:
            raise ValueError("local recovery needs a roster")
        self.config, self.world, self.transport, self.picture = config, world, transport, picture
        self.me = config.vehicle_id
        self.roster = config.roster
        self.keys = FleetKeys(config.fleet)
        self.pose, self.drive, self.busy, self.drops = pose, drive, busy, drops
        r = config.recovery
        self.node = AuctionNode(self.me, self.roster,
                                AuctionParams(bid_ms=r.bid_ms, answer_ms=r.answer_ms,
                                              speed_mps=config.orders.speed_m_s, hold_off_s=r.hold_off_s))
        self.clock = config.clock
        self.signer = signer or config.credentials.signer(self.clock.stamp_ms)
        self._verifier = config.credentials.verifier(
            window_ms=int(config.window_s * 1000), skew_ms=int(config.skew_s * 1000), extent=Extent.of(world),
            drops=drops, stream="auction", clock=self.clock.stamp_ms)
        # a frame may come first hand, over the other network, or passed on by any rover
        self._copies = Deduplicator(capacity=1024, ttl_s=max(10.0, config.window_s))
        self._radio = part(transport, XBeeTransport)
        #: how long an auction frame is worth passing on (ms): the longest an auction lasts
        self.relay_ms = r.bid_ms + 2 * r.answer_ms
        self._paths: dict[tuple[int, int], RepairBid] = {}
        self._orders: dict[int, int] = {}  # the order id each vehicle last said it executes
        self._heard_at: dict[int, float] = {}  # when each vehicle's state was last heard
        #: a winner not heard for this long (fleet seconds) is lost (`AuctionNode.vehicle_lost`)
        self.lost_s = max(2 * config.sensing.max_age_s, 3 / config.state_rate_hz)
        #: how far from a waypoint the vehicle counts as arrived (the daemon sets the
        #: autopilot's WP_RADIUS once read): the bid's path ends that deep in the goal region
        self.arrival_m = config.orders.arrival_tolerance_m
        self._shortest: ShortestPaths | None = None  # the planners of the last (clearance, arrival radius)
        self.move: _Move | None = None
        self._subs: list[Closeable] = []
        self._wake = asyncio.Event()
        self._bidding: set[asyncio.Task] = set()
        self._planner = PlannerThread()
        # a rover that has just started, or a unit just heard of, is not yet in every rover's
        # picture: the first rounds are invalid for want of hearing, not because anything strayed
        self.settle_s = 2 * (config.sensing.max_age_s + config.validity.period_s) + 1.0
        self._settled_at = math.inf
        self._started_at = math.inf
        self._formed = False  # every vehicle of the roster heard (or given up on), see `_settled`
        self._first_heard: dict[int, float] = {}
        #: how fast a repair drive goes, in this rover's clock (m/s): measured on the drives of
        #: every vehicle (the daemon starts it at the autopilot's WP_SPEED); it turns a bid's
        #: path into the time the units walk meanwhile
        self.drive_speed = config.recovery.drive_speed_m_s or config.orders.speed_m_s
        self.speed_samples = 0
        self._drive_seen: dict[int, tuple[float, float, float]] = {}  # vehicle -> (t, x, y) while driving
        #: when each unit was last awarded to a rover (this rover's own moves and awards heard)
        self.repaired_at: dict[int, float] = {}
        #: units whose events were opened before they left sight (proactive), by event
        self.proactive_events: set[tuple[int, int]] = set()

    # ------------------------------------------------------------------ wiring
    def start(self) -> list[asyncio.Task]:
        self._started_at = self.clock.now()
        self._settled_at = self._started_at + self.settle_s
        self._subs = [self.transport.subscribe(self.keys.auction(self.me), self._on_frame),
                      self.transport.subscribe(self.keys.auction_news(), self._on_frame)]
        if self._radio is not None:
            self._subs.append(self.transport.subscribe(self.keys.relay(), self._on_relayed))
        tasks = [asyncio.create_task(self._timers(), name="auction")]
        if self.config.recovery.path == "shortest":
            # the visibility graphs take a few hundred ms: build them before the first bid needs them
            tasks.append(asyncio.create_task(self._planner.run(self._shortest_paths), name="shortest paths"))
        return tasks

    def close(self) -> None:
        for sub in self._subs:
            sub.close()
        self._subs = []
        for task in self._bidding:
            task.cancel()
        self._planner.close()

    def on_decision(self, result: Decision | ValidityReport) -> None:
        """A validity decision of this rover or a report heard from another initiator."""
        now = self.clock.now()
        if not self._settled(now):
            return
        units, network = disconnection(result, self.roster)
        alive = self._alive(now)
        silent = tuple(v for v in alive if v not in network) if network else ()
        if silent:
            check, uids = self._picture_check(alive, now)
            if check is None:  # a position outside free space: this rover cannot judge
                return
            if not check.relay_connected:
                # the vehicles are split: the units the other part sees are missing from this
                # round, yet in sight; rejoining the relay network comes first (it brings them back)
                units = (NO_UNIT,)
            else:
                # the round ran out of time (a state late on a busy machine, a lost answer): the
                # units the silent vehicles see are missing from it, yet in sight. Only those
                # that the picture too shows out of every vehicle's sight have strayed
                unseen = {uids[j] for j in check.disconnected_units}
                if set(units) - unseen:
                    log.debug("round without vehicles %s: units %s missing from it, of which the picture "
                              "shows %s unseen", silent, units, sorted(unseen & set(units)))
                units = tuple(u for u in units if u in unseen)
        first = self.picture.first_heard
        # nobody can drive to a unit never heard of; one heard only just now may not be in every picture
        strayed = tuple(u for u in units if u == NO_UNIT or u in first and now - first[u] >= self.settle_s)
        if strayed != units:
            log.debug("units %s missing but not yet heard of long enough: %s", units,
                      {u: round(now - first[u], 1) if u in first else None for u in units})
        units = tuple(u for u in strayed if self._may_repair(u, now))
        if units:
            self._sync()
            self._emit(self.node.on_disconnected(units, network, now))
        if self.config.recovery.proactive and result.valid:
            self._anticipate(result, now)

    def _may_repair(self, unit: int, now: float) -> bool:
        """Not within `recovery.min_interval_s` of the unit's last award, and not disputed by a camera."""
        last = self.repaired_at.get(unit)
        if last is not None and now - last < self.config.recovery.min_interval_s:
            log.debug("unit %d was awarded %.1f s ago: not repaired again yet", unit, now - last)
            return False
        if self.picture.disputed_until.get(unit, -math.inf) > now:
            log.debug("unit %d: its beacon disagrees with a camera; not acted on", unit)
            return False
        return True

    def _anticipate(self, result: Decision | ValidityReport, now: float) -> None:
        """Proactive repair: with the network valid, open an event for a unit whose predicted walk
        leaves every vehicle's sight within `recovery.proactive_lead_s` (`planning.anticipate`)."""
        network = tuple(self.roster.vehicles) if isinstance(result, ValidityReport) else \
            tuple(v for v in self.roster.vehicles if v in result.covered)
        if not network or min(network) != self.me:
            return  # only the auctioneer opens events
        inputs = self._bid_inputs(None)
        if inputs is None:
            return
        vids, poses, uids, units = inputs
        lead = self.config.recovery.proactive_lead_s
        leaving = []
        for k, u in enumerate(uids):
            v = self.picture.velocity.get(u)
            if v is None or math.hypot(*v) < 0.05 or u not in self.picture.first_heard or \
                    now - self.picture.first_heard[u] < self.settle_s or not self._may_repair(u, now):
                continue
            try:
                t = exit_time(self.world, poses[:, :2], units[k], v, horizon=lead, step=lead / 16,
                              sight_range=self.config.sensing.range_m)
            except SightlinkError:
                continue
            if 0 < t <= lead:
                leaving.append(u)
        if leaving:
            log.info("units %s predicted to leave sight within %.1f s: repairing ahead", leaving, lead)
            out = self.node.on_disconnected(leaving, network, now)
            self.proactive_events |= {o.event for o in out if isinstance(o, NeedBid)}
            while len(self.proactive_events) > 64:
                self.proactive_events.pop()
            self._emit(out)

    def _settled(self, now: float) -> bool:
        """The rover has had time to hear the fleet: `settle_s` after its start and after the
        first state of every vehicle of the roster (one not heard by `FORM_S` settle times
        after the start counts as absent: the fleet works without it)."""
        if now < self._settled_at:
            return False
        if self._formed:
            return True
        unheard = [v for v in self.roster.vehicles if v != self.me and v not in self._heard_at]
        if unheard and now < self._started_at + FORM_S * self.settle_s:
            return False
        if unheard:
            log.info("vehicles %s never heard since the start: the fleet goes on without them", unheard)
        else:
            latest = max((self._first_heard[v] for v in self.roster.vehicles if v != self.me), default=-math.inf)
            self._settled_at = max(self._settled_at, latest + self.settle_s)
        self._formed = True
        return now >= self._settled_at

    def _alive(self, now: float) -> tuple[int, ...]:
        """The other vehicles of the roster heard within `lost_s` (a dead rover's split is not
        worth repairing, nor does it answer a round)."""
        vehicles = self.picture.vehicles
        return tuple(v for v in self.roster.vehicles
                     if v != self.me and v in vehicles and now - vehicles[v].heard_s <= self.lost_s)

    def _picture_check(self, alive: tuple[int, ...], now: float):
        """(`planning.network.check_network` of the picture, the unit ids by column): the
        `alive` vehicles, this one at its own pose, and the units where they probably are.
        (None, ids) if a position is outside free space."""
        vehicles, max_age = self.picture.vehicles, self.config.sensing.max_age_s
        points = [(vehicles[v].x, vehicles[v].y) for v in alive]
        pose = self.pose()
        if pose is not None:
            points.append(pose[:2])
        uids = sorted(self.picture.units)
        units = [self.picture.unit_estimate(u, now, max_age, self.world) for u in uids]
        try:
            return check_network(self.world, np.array(points, float), np.array(units, float).reshape(-1, 2),
                                 sight_range=self.config.sensing.range_m), uids
        except SightlinkError:
            return None, uids

    def _sync(self) -> None:
        """Tell the auction whether the vehicle executes an order of another sender."""
        self.node.engaged = self.busy() and self.move is None

    def _check_winners(self, now: float) -> None:
        """A winner whose states stopped for `lost_s` is lost: its unit may be auctioned again."""
        for unit, winner in self.node.driving().items():
            heard = self._heard_at.get(winner)
            if winner != self.me and heard is not None and now - heard > self.lost_s:
                log.info("vehicle %d, driving for unit %d, not heard for %.1f s: lost", winner, unit, now - heard)
                self.node.vehicle_lost(winner, now)

    def heard_state(self, state: VehicleState, now: float) -> None:
        """Another vehicle's state: an order id, then none, is the end of its drive, which ends
        the quiet time of the units it was awarded (`AuctionNode.drive_ended`)."""
        before = self._orders.get(state.vehicle_id, 0)
        self._orders[state.vehicle_id] = state.order_id
        self._heard_at[state.vehicle_id] = now
        self._first_heard.setdefault(state.vehicle_id, now)
        if before and not state.order_id:
            self.node.drive_ended(state.vehicle_id, now)
        if state.order_id and state.x is not None and state.y is not None:
            self._speed_sample(state.vehicle_id, now, state.x, state.y)
        else:
            self._drive_seen.pop(state.vehicle_id, None)

    def _speed_sample(self, vehicle: int, now: float, x: float, y: float) -> None:
        """A position of a vehicle that drives an order: its average speed over a second or more
        joins the drive-speed estimate (in this rover's clock, whatever the simulation's speed)."""
        seen = self._drive_seen.get(vehicle)
        if seen is None or now - seen[0] > 5.0:
            self._drive_seen[vehicle] = (now, x, y)
            return
        dt = now - seen[0]
        if dt < 1.0:
            return
        speed = math.hypot(x - seen[1], y - seen[2]) / dt
        self._drive_seen[vehicle] = (now, x, y)
        if speed < 0.2:
            return  # turning on the spot or stopping: not the drive's pace
        gain = 1.0 if self.speed_samples == 0 else SPEED_GAIN
        self.drive_speed += gain * (speed - self.drive_speed)
        self.speed_samples += 1

    def progress(self, message: OrderProgress) -> None:
        """The order machine's progress: the end of a move is its outcome."""
        m = self.move
        if m is None or message.order_id != m.order_id:
            return
        if message.status == ProgressStatus.EN_ROUTE:
            pose = self.pose()
            if pose is not None:
                self._speed_sample(self.me, self.clock.now(), pose[0], pose[1])
            return
        self._drive_seen.pop(self.me, None)
        self._end_move(message.status.name.lower())

    # ------------------------------------------------------------------ frames
    def _on_relayed(self, key: str, payload: bytes) -> None:
        head = peek_header(payload)
        if not isinstance(head, Rejection) and head[1] in _AUCTION_CODES:
            self._on_frame(key, payload)  # the beacons on this key are the picture's

    def _on_frame(self, key: str, payload: bytes) -> None:
        if not self._copies.first(identity("auction", payload)):
            return  # heard already: first hand, over the other network or passed on
        self._verifier.deliver(key, payload, lambda frame, _: self._on_auction(frame, payload), _AUCTION)

    def _on_auction(self, frame: Frame, payload: bytes) -> None:
        """An authentic auction frame that its sender may send (`comms.auth.PERMITTED`)."""
        if frame.sender == self.me:
            return  # our own frame coming back
        message = frame.message
        to_auctioneer = isinstance(message, (AuctionBid, AuctionAnswer))
        if not (to_auctioneer and message.auctioneer == self.me) and \
                self.clock.age_s(frame.timestamp_ms) * 1000 < self.relay_ms:
            self._pass_on(payload)
        if to_auctioneer and message.auctioneer != self.me:
            return  # for another auctioneer: passed on, nothing to do here
        if isinstance(message, AuctionAward) and message.kind == AwardKind.AWARDED:
            self.repaired_at[message.unit] = self.clock.now()
        self._sync()
        self._emit(self.node.handle(frame.sender, message, self.clock.now()))

    def _pass_on(self, payload: bytes) -> None:
        """Send `payload` on over the radio, on this rover's relay key (see the module docstring)."""
        if self._radio is not None:
            self._spawn(self._publish(self.keys.relay(self.me), payload, self._radio))

    # ------------------------------------------------------------------ outputs
    def _emit(self, outputs: list) -> None:
        for out in outputs:
            out = self._unless_proactive(out)
            if isinstance(out, Send):
                key = self.keys.auction(out.to) if out.to is not None else self.keys.auction_news(self.me)
                payload = self.signer.seal(out.message)
                self._spawn(self._publish(key, payload))
                if out.to is not None:
                    self._pass_on(payload)  # the addressee may be out of this radio's reach
            elif isinstance(out, NeedBid):
                self._spawn(self._bid(out))
            elif isinstance(out, Move):
                self.repaired_at[out.unit] = self.clock.now()
                self._spawn(self._start_move(out))
            elif isinstance(out, Outcome):
                self._outcome(out)
        self._wake.set()

    def _unless_proactive(self, out):
        """A proactive event that no rover can serve ends CANCELLED, not with the ground station
        asked: the unit is still in sight."""
        if isinstance(out, Send) and isinstance(out.message, AuctionAward) and \
                out.message.kind == AwardKind.GROUND_STATION and \
                (out.message.auctioneer, out.message.event) in self.proactive_events:
            return Send(out.to, replace(out.message, kind=AwardKind.CANCELLED))
        if isinstance(out, Outcome) and out.event in self.proactive_events and out.kind == "ground_station":
            return replace(out, kind="cancelled")
        return out

    def _spawn(self, coro) -> None:
        task = asyncio.ensure_future(coro)
        self._bidding.add(task)
        task.add_done_callback(self._bidding.discard)

    async def _publish(self, key: str, payload: bytes, transport: Transport | None = None) -> None:
        try:
            await (transport or self.transport).publish(key, payload)
        except TransportError as exc:  # a lost frame: the auction repeats what matters
            log.debug("auction frame not sent on %s: %s", key, exc)

    async def _timers(self) -> None:
        try:
            while True:
                self._sync()
                self._check_winners(self.clock.now())
                self._emit(self.node.tick(self.clock.now()))
                self._wake.clear()
                wakeup = self.node.next_wakeup()
                timeout = 1.0 if wakeup is None else min(1.0, max(0.0, wakeup - self.clock.now()))
                await self.clock.wait(self._wake, timeout)
        finally:
            self.close()

    # ------------------------------------------------------------------ bids
    async def _bid(self, need: NeedBid) -> None:
        bid = None
        began = self.clock.now()
        if not self._may_repair(need.unit, self.clock.now()):
            self._emit(self.node.bid(need.event, None, self.clock.now()))
            return
        while not self.busy() and self.node.holding is None:
            # the bid must reach the auctioneer before its window closes: the way there is
            # wall time (a busy loop, the transport), so the margin is too
            margin = BID_MARGIN_S + BID_MARGIN_WALL_S * self.clock.rate
            until = min(need.deadline - margin, self.clock.now() + self.config.recovery.plan_time_s)
            try:
                bid = await self._compute_bid(need.unit, until, need.deadline)
            except Exception:  # noqa: BLE001 - a planner failure is no bid, never a dead daemon
                log.exception("bid for unit %d failed", need.unit)
            # the round saw the unit go before this rover's picture did (beacons arrive a
            # little apart): look again while the bidding window allows
            if bid is None or bid.reason != REASONS[0] or self.clock.now() + RECHECK_S + 0.3 > need.deadline:
                break
            await self.clock.sleep(RECHECK_S)
        if bid is not None and bid.reason == REASONS[0] and need.event[0] == self.me:
            # the auctioneer itself sees nothing to repair: end the event rather than ask the
            # ground station to move rovers for a unit that is in sight
            log.info("event %d/%08x, unit %d: in sight after all; withdrawn", *need.event, need.unit)
            self._emit(self.node.withdraw(need.event, self.clock.now()))
            return
        cost = bid.cost if bid is not None and bid.can_help else None
        if bid is not None and bid.can_help:
            self._paths[need.event] = bid
            while len(self._paths) > 16:
                self._paths.pop(next(iter(self._paths)))
        log.info("event %d/%08x, unit %d: %s (%.2f s after the call, %.2f s before its window closes)",
                 need.event[0], need.event[1], need.unit,
                 f"bid {cost:.1f} m" if cost is not None else
                 f"no bid ({bid.reason if bid is not None else 'busy or no position'})",
                 self.clock.now() - began, need.deadline - self.clock.now())
        self._sync()
        self._emit(self.node.bid(need.event, cost, self.clock.now()))

    async def _compute_bid(self, unit: int, until: float, deadline: float) -> RepairBid | None:
        """This rover's bid from the fleet's picture, planned in a worker thread."""
        inputs = self._bid_inputs(unit)
        if inputs is None:
            return None
        look = None
        r = self.config.recovery
        if r.lookahead or r.proactive:  # a unit still in sight can only be bid for by looking ahead
            uids = inputs[2]
            velocities = np.array([self.picture.velocity.get(u, (0.0, 0.0)) for u in uids], float)
            # the drive starts once the auction is decided: the bidding window's rest and an answer
            latency = max(0.0, deadline - self.clock.now()) + r.answer_ms / 2000
            look = (velocities, Lookahead(self.drive_speed, latency, r.dwell_s))
        return await self._planner.run(self._plan_bid, unit, until, *inputs, look)

    def _bid_inputs(self, unit: int | None):
        """(vehicle ids, poses, unit ids, unit positions) from the picture, copied in the loop
        (the picture changes under a thread that would read it), or None."""
        pose = self.pose()
        if pose is None or (unit is not None and unit != NO_UNIT and unit not in self.picture.units):
            return None  # no position of its own, or never heard where the unit is
        now = self.clock.now()
        max_age = self.config.sensing.max_age_s
        others = sorted(v for v, s in self.picture.vehicles.items() if now - s.heard_s <= max_age and v != self.me)
        poses = [pose] + [(self.picture.vehicles[v].x, self.picture.vehicles[v].y,
                           math.radians(self.picture.yaw_deg.get(v, 0.0))) for v in others]
        uids = sorted(self.picture.units)
        units = [self.picture.unit_estimate(u, now, max_age, self.world) for u in uids]
        return [self.me] + others, np.array(poses, float), uids, np.array(units, float)

    def _clearance(self) -> float:
        """The clearance a bid's path keeps: the orders' own; a car path's grown by the sag of
        its chords once thinned to waypoints (a shortest path's legs are straight already: a
        larger clearance would only keep a rover that stands near a wall from bidding)."""
        r = self.config.recovery
        if r.path == "shortest":
            return self.config.orders.clearance_m
        return self.config.orders.clearance_m + r.waypoint_spacing_m ** 2 / (8 * r.turning_radius_m)

    def _shortest_paths(self) -> ShortestPaths:
        """Blocking: the shortest-path planners for this rover's clearance and arrival radius,
        built again only when the arrival radius changes (the autopilot's WP_RADIUS read)."""
        clearance, tolerance = self._clearance(), self.arrival_m
        have = self._shortest
        if have is None or have.clearance != clearance or have.tolerance != tolerance:
            have = self._shortest = ShortestPaths.build(self.world, clearance, tolerance)
        return have

    def _plan_bid(self, unit: int, until: float, vids, poses, uids, units, look=None) -> RepairBid | None:
        """Blocking: `planning.repair.repair_bid` with this rover's vehicle (and, for a car path,
        its time budget); `look` (velocities, Lookahead) aims at where the units will be."""
        r = self.config.recovery
        velocities, lookahead = look if look is not None else (None, None)
        shortest = self._shortest_paths() if r.path == "shortest" else None
        try:
            return repair_bid(self.world, vids, poses, uids, units, self.me, None if unit == NO_UNIT else unit,
                              turning_radius=r.turning_radius_m, clearance=self._clearance(),
                              tolerance=shortest.tolerance if shortest is not None else self.arrival_m,
                              sight_range=self.config.sensing.range_m, vehicle=r.vehicle, iterations=r.iterations,
                              stop=None if shortest is not None else (lambda _i: self.clock.now() >= until),
                              seed=secrets.randbits(31), velocities=velocities, lookahead=lookahead,
                              shortest=shortest)
        except SightlinkError as exc:  # a member outside free space, say: this rover cannot judge
            log.warning("no bid for unit %d: %s", unit, exc)
            return None

    # ------------------------------------------------------------------ moves
    async def _start_move(self, move: Move) -> None:
        bid = self._paths.get(move.event)
        decision = {"event": list(move.event), "unit": move.unit, "kind": "move", "winner": self.me,
                    "cost": move.cost, "t": self.clock.stamp_ms() / 1000}
        if bid is None or bid.path is None or (self.busy() and self.move is None):
            decision.update(outcome="failed", why="no path kept for this event" if bid is None or bid.path is None
                            else "an order of another sender in progress")
            self.node.finish(move.event, self.clock.now())
            self._decide(decision)
            return
        cfg = self.config
        if move.event in self.proactive_events:
            decision["proactive"] = True
        corners = bid.waypoints
        if corners is not None and bid.goal_region is not None and len(corners):
            pose = self.pose()
            start = np.asarray(pose[:2] if pose is not None else bid.path[0, :2], float)
            goal = bid.goal_region  # the planners too are built in the thread, if the arrival radius changed
            legs = await self._planner.run(lambda: self._shortest_paths().legs(start, goal))
            if legs is not None:
                corners = legs.path[1:]
        if corners is not None and len(corners) <= cfg.orders.max_waypoints:
            waypoints = [(float(x), float(y)) for x, y in corners]  # the shortest path's corners
        else:
            waypoints = thin_path(bid.path, cfg.recovery.waypoint_spacing_m, cfg.orders.max_waypoints)
        decision["path"] = [[round(x, 2), round(y, 2)] for x, y in waypoints]
        if waypoints and not self.world.contains(np.array(waypoints, float)).all():
            # a path is planned in the world; a waypoint outside it means a bad picture: never drive it
            decision.update(outcome="refused: outside the world")
            self.node.finish(move.event, self.clock.now())
            self._decide(decision)
            return
        if not waypoints:  # already in the goal region
            decision["outcome"] = "arrived"
            self.node.finish(move.event, self.clock.now())
            self._decide(decision)
            return
        order = RelocationOrder(secrets.randbits(32) | 1, self.me, tuple(waypoints), self.clock.stamp_ms() + 60_000)
        self.move = _Move(move.event, move.unit, order.order_id, self.clock.now(), decision)
        reply = self.drive(order)
        if asyncio.iscoroutine(reply) or isinstance(reply, asyncio.Future):
            reply = await reply
        if isinstance(reply, OrderRefusal):
            self._end_move(f"refused: {reply.reason.name.lower()}")
        else:
            log.info("event %d/%08x: driving to repair unit %d (%d waypoints, %.1f m)", move.event[0],
                     move.event[1], move.unit, len(waypoints), move.cost)

    def _end_move(self, outcome: str) -> None:
        m, self.move = self.move, None
        if m is None:
            return
        self.node.finish(m.event, self.clock.now())
        m.decision.update(outcome=outcome, drive_s=round(self.clock.now() - m.started, 2))
        self._decide(m.decision)

    def _outcome(self, out: Outcome) -> None:
        self._decide({"event": list(out.event), "unit": out.unit, "kind": out.kind, "winner": out.winner,
                      "cost": out.cost, "bids": {str(k): v for k, v in out.bids.items()},
                      "declined": list(out.declined), "duration_s": round(out.duration_s, 3), "t": self.clock.stamp_ms() / 1000})

    def _decide(self, decision: dict) -> None:
        decision = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in decision.items()}
        log.info("repair decision: %s", decision)
        self._spawn(self._publish(self.keys.repair(self.me), seal_json(self.signer, decision)))
