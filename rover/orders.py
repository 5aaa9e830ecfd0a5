"""The rover's order state machine: pure, no I/O and no clock of its own.

Problem: a relocation order must end — arrived, or stopped safely with a reason — whatever
the autopilot, the link or the world do, and what is driven must be what was checked. The
machine takes events (an authenticated order, a telemetry snapshot, the outcome of a start,
the passing of time) and returns the reply and the effects the daemon's I/O shell carries
out (`Start`, `Goto`, `Hold`, `CancelStart`, `Publish`, `Journal`). Every rule lives here,
so it is tested without processes or sockets.

Rules
-----
- Acceptance (the reply): not expired and not valid for longer than `max_expiry_s`, at most
  `max_waypoints`, the autopilot linked, a position no older than `position_max_age_s`, and
  the whole path — from where the vehicle is — clear in the world grown by `clearance_m`
  (`planning.world.inflate`; for the mission method grown by WP_RADIUS too, since AUTO turns
  for the next waypoint once within WP_RADIUS of the current one). The ack comes before
  arming: starting is an effect, and its failure is reported as progress.
- Start: cancellable; it must finish within `start_timeout_s`, else it is cancelled for good
  (nothing of it reaches the autopilot afterwards) and the vehicle is held.
- Arrival follows the autopilot: waypoint k is reached once the autopilot reports
  MISSION_ITEM_REACHED for it (and the vehicle is near it), or once the vehicle is within the
  autopilot's own WP_RADIUS (read over the parameter protocol), where ArduPilot stops.
- Each next leg is checked again from where the vehicle really is (a fresh position), in
  the grown world; a leg that is not clear ends the order BLOCKED and holds the vehicle.
- Every order has a deadline: `start_timeout_s + deadline_factor · length / speed +
  deadline_margin_s` (speed: the autopilot's WP_SPEED, else `speed_m_s`); past it the order
  is TIMED_OUT. No `stall_progress_m` of progress along the path for `stall_timeout_s`:
  STALLED. Both hold the vehicle. A lost link FAILS the order (the autopilot's GCS failsafe
  holds the vehicle if it stops hearing the daemon); a mode changed by someone else ABORTS
  it (the rover does not fight a pilot or the autopilot's own failsafe).

Complexity: a path check is O(n · E) for n waypoints and E world edges; everything else O(1)
per event.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from comms.messages import (
    Mode, OrderAck, OrderProgress, OrderRefusal, ProgressStatus, RefusalReason, RelocationOrder,
)
from comms.codec import WAYPOINTS_PER_PART
from planning.visibility import visible_pairs
from planning.world import World, inflate
from rover.autopilot.telemetry import Telemetry
from rover.config import OrderConfig

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- the path check
def check_path(world: World, start: Sequence[float], waypoints: Sequence[Sequence[float]]
               ) -> tuple[RefusalReason, int] | None:
    """Why the path start → waypoints[0] → … may not be driven in `world`, or None when it may.

    Waypoint k must be finite and in closed free space (OUTSIDE_BOUNDARY or
    WAYPOINT_IN_OBSTACLE, index k); leg k, from waypoint k-1 (the vehicle for k = 0) to
    waypoint k, must be a line of sight (LEG_BLOCKED, index k). Waypoints are checked before
    legs, so the reason names the most specific fault. O(n · E) for n waypoints, E world edges.
    """
    pts = np.asarray(waypoints, dtype=float).reshape(-1, 2)
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        return RefusalReason.BAD_WAYPOINT, int(np.argmin(finite))
    inside = world.contains(pts)
    if not inside.all():
        k = int(np.argmin(inside))
        in_obstacle = world.obstacle_index(pts[k:k + 1])[0] >= 0
        return (RefusalReason.WAYPOINT_IN_OBSTACLE if in_obstacle else RefusalReason.OUTSIDE_BOUNDARY), k
    starts = np.vstack([np.asarray(start, dtype=float).reshape(1, 2), pts[:-1]])
    clear = visible_pairs(world, starts, pts)
    if not clear.all():
        return RefusalReason.LEG_BLOCKED, int(np.argmin(clear))
    return None


def path_length(start: Sequence[float], waypoints: Sequence[Sequence[float]]) -> float:
    pts = np.vstack([np.asarray(start, float).reshape(1, 2), np.asarray(waypoints, float).reshape(-1, 2)])
    return float(np.hypot(*np.diff(pts, axis=0).T).sum())


# --------------------------------------------------------------------------- effects
@dataclass(frozen=True)
class Start:
    """Hand the order to the autopilot: GUIDED to `target` (method guided), or upload
    `waypoints` and run them in AUTO (method mission); arm first when `arm`."""

    order_id: int
    method: str
    target: tuple[float, float]
    waypoints: tuple[tuple[float, float], ...]
    arm: bool


@dataclass(frozen=True)
class Goto:
    order_id: int
    target: tuple[float, float]


@dataclass(frozen=True)
class Hold:
    reason: str


@dataclass(frozen=True)
class CancelStart:
    order_id: int


@dataclass(frozen=True)
class Publish:
    message: OrderProgress


@dataclass(frozen=True)
class Journal:
    event: str  # "accepted" or "ended"
    order_id: int
    fields: dict


Effect = Start | Goto | Hold | CancelStart | Publish | Journal


@dataclass(frozen=True)
class Limits:
    """What the autopilot says about itself (parameter protocol), with the configured fallbacks."""

    wp_radius_m: float
    speed_m_s: float


@dataclass
class _Active:
    order: RelocationOrder
    sender: int
    phase: str  # "starting" | "driving"
    accepted_at: float
    start_deadline: float
    deadline: float
    reached: int = 0
    target_sent_count: int = 0  # telemetry.reached_count when the current target was sent
    best_remaining: float = math.inf
    last_progress: float = 0.0
    next_report: float = 0.0


class OrderMachine:
    """One vehicle's orders. Feed it events; carry out what it returns."""

    def __init__(self, vehicle_id: int, world: World, config: OrderConfig, *, arm: bool,
                 limits: Limits | None = None) -> None:
        self.me = vehicle_id
        self.world = world
        self.cfg = config
        self.arm = arm
        self.limits = limits or Limits(config.arrival_tolerance_m, config.speed_m_s)
        self._grown: dict[float, World] = {}
        self.active: _Active | None = None
        self.last: Telemetry = Telemetry()

    # ---------------------------------------------------------------- queries
    @property
    def order_id(self) -> int:
        return self.active.order.order_id if self.active is not None else 0

    def grown_world(self) -> World:
        """The world every check uses: obstacles grown and the boundary shrunk."""
        margin = self.cfg.clearance_m + (self.limits.wp_radius_m if self.cfg.method == "mission" else 0.0)
        margin = round(margin, 3)
        if margin not in self._grown:
            self._grown[margin] = inflate(self.world, margin)
        return self._grown[margin]

    def set_limits(self, limits: Limits) -> None:
        self.limits = limits

    def deadline_for(self, length_m: float) -> float:
        """Seconds an order of `length_m` may take, from acceptance."""
        c = self.cfg
        return c.start_timeout_s + c.deadline_factor * length_m / self.limits.speed_m_s + c.deadline_margin_s

    def _position(self, t: Telemetry, now: float) -> tuple[float, float] | None:
        age = t.position_age(now)
        if not t.connected or t.x is None or t.y is None or age is None or age > self.cfg.position_max_age_s:
            return None
        return (t.x, t.y)

    # ---------------------------------------------------------------- events
    def order(self, order: RelocationOrder, sender: int, now: float, now_ms: int
              ) -> tuple[OrderAck | OrderRefusal, list[Effect]]:
        """An authenticated, reassembled order: the reply, and what to do."""
        def refuse(reason: RefusalReason, index: int = 0):
            log.warning("order %d refused: %s (index %d)", order.order_id, reason.name, index)
            return OrderRefusal(order.order_id, self.me, reason, min(index, 0xFFFF)), []

        cfg, t = self.cfg, self.last
        if order.vehicle_id != self.me:
            return refuse(RefusalReason.WRONG_VEHICLE)
        if order.expiry_ms < now_ms or order.expiry_ms > now_ms + cfg.max_expiry_s * 1000:
            return refuse(RefusalReason.EXPIRED)
        if len(order.waypoints) > cfg.max_waypoints:
            return refuse(RefusalReason.TOO_MANY_WAYPOINTS, cfg.max_waypoints)
        if not t.connected:
            return refuse(RefusalReason.AUTOPILOT_DOWN)
        here = self._position(t, now)
        if here is None:
            return refuse(RefusalReason.NO_POSITION)
        verdict = check_path(self.grown_world(), here, order.waypoints)
        if verdict is not None:
            return refuse(*verdict)
        effects = self._end(ProgressStatus.ABORTED, "replaced by a newer order", hold=False)
        length = path_length(here, order.waypoints)
        self.active = _Active(order, sender, "starting", now, now + cfg.start_timeout_s,
                              now + self.deadline_for(length))
        log.info("order %d accepted: %d waypoints, %.1f m, deadline %.0f s", order.order_id,
                 len(order.waypoints), length, self.active.deadline - now)
        effects += [Journal("accepted", order.order_id, {"sender": sender, "expiry_ms": order.expiry_ms,
                                                          "waypoints": [list(p) for p in order.waypoints]}),
                    Start(order.order_id, cfg.method, tuple(order.waypoints[0]), tuple(order.waypoints),
                          self.arm)]
        parts = -(-len(order.waypoints) // WAYPOINTS_PER_PART)
        return OrderAck(order.order_id, self.me, parts, parts, True), effects

    def started(self, order_id: int, error: str | None, now: float) -> list[Effect]:
        """The shell's Start finished: `error` None when the autopilot took the order."""
        a = self.active
        if a is None or a.order.order_id != order_id or a.phase != "starting":
            return []  # a start that was cancelled meanwhile
        if error is not None:
            log.error("order %d: the autopilot did not take it: %s", order_id, error)
            return self._end(ProgressStatus.FAILED, error)
        a.phase = "driving"
        a.last_progress = now
        a.target_sent_count = self.last.reached_count
        a.next_report = now
        return self._report(now)

    def telemetry(self, t: Telemetry, now: float) -> list[Effect]:
        """A new snapshot from the autopilot."""
        self.last = t
        a = self.active
        if a is None or a.phase != "driving":
            return []
        if not t.connected:
            return self._end(ProgressStatus.FAILED, "autopilot link lost", hold=False)
        mission = self.cfg.method == "mission"
        want = Mode.AUTO if mission else Mode.GUIDED
        points = a.order.waypoints
        if mission:
            if t.reached_count > a.target_sent_count and 1 <= t.mission_reached <= len(points):
                a.reached = max(a.reached, t.mission_reached)
            elif t.mission_current >= 2:
                a.reached = max(a.reached, min(t.mission_current - 1, len(points) - 1))
            if a.reached >= len(points):
                return self._arrive()
        else:
            target = points[a.reached]
            d = t.distance_to_xy(*target)
            said = t.reached_count > a.target_sent_count and d <= self.limits.wp_radius_m + 1.0
            if said or d <= self.limits.wp_radius_m:
                a.reached += 1
                log.info("order %d: waypoint %d of %d reached (%.2f m off)", a.order.order_id, a.reached,
                         len(points), d)
                if a.reached >= len(points):
                    return self._arrive()
                return self._next_leg(t, now)
        if t.mode != want:
            return self._end(ProgressStatus.ABORTED, f"the autopilot left {want.name} for {t.mode_name}",
                             hold=False)
        remaining = self.remaining(t)
        if remaining < a.best_remaining - self.cfg.stall_progress_m:
            a.best_remaining = remaining
            a.last_progress = now
        return []

    def tick(self, now: float) -> list[Effect]:
        """Time passes: start timeouts, deadlines, stalls, progress reports."""
        a = self.active
        if a is None:
            return []
        if a.phase == "starting":
            if now > a.start_deadline:
                return self._end(ProgressStatus.FAILED, f"not started within {self.cfg.start_timeout_s:g} s")
            return []
        if now > a.deadline:
            return self._end(ProgressStatus.TIMED_OUT, f"past its deadline of {a.deadline - a.accepted_at:.0f} s")
        if now - a.last_progress > self.cfg.stall_timeout_s:
            return self._end(ProgressStatus.STALLED,
                             f"no progress for {self.cfg.stall_timeout_s:g} s ({self.remaining(self.last):.1f} m to go)")
        return self._report(now)

    def shutdown(self) -> list[Effect]:
        return self._end(ProgressStatus.ABORTED, "the daemon is stopping")

    # ---------------------------------------------------------------- helpers
    def remaining(self, t: Telemetry) -> float:
        a = self.active
        if a is None or a.reached >= len(a.order.waypoints):
            return 0.0
        if t.x is None or t.y is None:
            return math.inf
        return path_length((t.x, t.y), a.order.waypoints[a.reached:])

    def _progress(self, status: ProgressStatus) -> OrderProgress:
        a = self.active
        remaining = self.remaining(self.last)
        return OrderProgress(a.order.order_id, self.me, status, a.reached, len(a.order.waypoints),
                             remaining if math.isfinite(remaining) else 0.0)

    def _report(self, now: float) -> list[Effect]:
        a = self.active
        if now < a.next_report:
            return []
        a.next_report = now + 1.0 / self.cfg.progress_rate_hz
        return [Publish(self._progress(ProgressStatus.EN_ROUTE))]

    def _next_leg(self, t: Telemetry, now: float) -> list[Effect]:
        a = self.active
        here = self._position(t, now)
        if here is None:
            return self._end(ProgressStatus.BLOCKED, "no fresh position to check the next leg from")
        target = a.order.waypoints[a.reached]
        verdict = check_path(self.grown_world(), here, [target])
        if verdict is not None:
            return self._end(ProgressStatus.BLOCKED, f"leg {a.reached} from ({here[0]:.2f}, {here[1]:.2f}) "
                                                     f"is not clear: {verdict[0].name.lower()}")
        a.target_sent_count = t.reached_count
        a.last_progress = now
        a.best_remaining = self.remaining(t)
        a.next_report = now
        return [Goto(a.order.order_id, tuple(target))] + self._report(now)

    def _arrive(self) -> list[Effect]:
        a = self.active
        log.info("order %d arrived at (%.2f, %.2f)", a.order.order_id, self.last.x, self.last.y)
        return self._end(ProgressStatus.ARRIVED, "arrived", hold=self.cfg.hold_on_arrival)

    def _end(self, status: ProgressStatus, why: str, hold: bool = True) -> list[Effect]:
        a = self.active
        if a is None:
            return []
        if status != ProgressStatus.ARRIVED:
            log.warning("order %d %s: %s", a.order.order_id, status.name.lower(), why)
        effects: list[Effect] = []
        if a.phase == "starting":
            effects.append(CancelStart(a.order.order_id))
            hold = True  # a start may have changed the mode or armed: stop whatever it did
        if hold:
            effects.append(Hold(f"order {a.order.order_id} {status.name.lower()}"))
        effects.append(Publish(self._progress(status)))
        effects.append(Journal("ended", a.order.order_id, {"status": status.name.lower(), "why": why}))
        self.active = None
        return effects


__all__ = ["OrderMachine", "Limits", "Start", "Goto", "Hold", "CancelStart", "Publish", "Journal", "Effect",
           "check_path", "path_length"]
