"""The vehicle's body and its motion: a kinematic bicycle (wheelbase, steering limit, maximum
speed, acceleration and turn rate) driven toward the current mode's target (GUIDED's, RTL's
home, AUTO's waypoint): steer in proportion to the bearing error, slow down for large
errors and near the target, drive straight when the target lies inside the minimum turning
circle (so it never orbits). O(fence vertices) per step (avoidance).
"""

from __future__ import annotations

import dataclasses
import math

from sim.vehicle.common import AUTO, GUIDED, RTL, _wrap, log, mav


@dataclasses.dataclass(frozen=True)
class VehicleParams:
    """Limits of the simulated rover (SI units, angles in degrees)."""

    max_speed: float = 3.0           # m/s
    max_turn_rate: float = 90.0      # deg/s
    max_accel: float = 2.0           # m/s²
    wheelbase: float = 0.5           # m
    max_steer: float = 35.0          # deg
    wp_radius: float = 3.0           # m: initial WP_RADIUS (rover.parm's value for SITL)
    stop_radius: float = 0.3         # m: an RTL target counts as reached within this


@dataclasses.dataclass
class Bicycle:
    """Kinematic bicycle state: local metres (x east, y north), heading clockwise from north."""

    x: float = 0.0
    y: float = 0.0
    heading: float = 0.0  # radians
    speed: float = 0.0    # m/s, forward
    yaw_rate: float = 0.0

    def step(self, p: VehicleParams, dt: float, target: tuple[float, float] | None,
             stop_radius: float, speed_limit: float = math.inf) -> bool:
        """Advance by `dt` s toward `target` (None = stop); True when within `stop_radius`.

        `speed_limit` caps the speed (fence avoidance); at a cap near zero the vehicle does
        not turn either, as ArduPilot's simple avoidance stops it (Rover/mode.cpp).
        """
        steer = 0.0
        want = 0.0
        arrived = False
        if target is not None:
            dx, dy = target[0] - self.x, target[1] - self.y
            dist = math.hypot(dx, dy)
            arrived = dist <= stop_radius
            if not arrived:
                err = _wrap(math.atan2(dx, dy) - self.heading)
                max_steer = math.radians(p.max_steer)
                r_min = max(p.wheelbase / math.tan(max_steer),
                            abs(self.speed) / math.radians(p.max_turn_rate))
                side = 1.0 if err > 0 else -1.0  # +: turn right (clockwise)
                cx = self.x + side * r_min * math.cos(self.heading)
                cy = self.y - side * r_min * math.sin(self.heading)
                inside_circle = math.hypot(target[0] - cx, target[1] - cy) < 0.95 * r_min
                steer = 0.0 if inside_circle else max(-max_steer, min(max_steer, 2.0 * err))
                # brake so as to stop at the target; creep while the bearing is far off
                want = min(p.max_speed, math.sqrt(2.0 * p.max_accel * 0.5 * dist))
                want *= max(0.2, math.cos(err)) if not inside_circle else 0.5
                want = min(want, speed_limit)
                if speed_limit < 0.05:
                    steer = 0.0
        dv = max(-p.max_accel * dt, min(p.max_accel * dt, want - self.speed))
        self.speed += dv
        rate = self.speed / p.wheelbase * math.tan(steer)
        limit = math.radians(p.max_turn_rate)
        self.yaw_rate = max(-limit, min(limit, rate))
        self.heading = (self.heading + self.yaw_rate * dt) % (2.0 * math.pi)
        self.x += self.speed * math.sin(self.heading) * dt
        self.y += self.speed * math.cos(self.heading) * dt
        return arrived


class Motion:
    """Stepping the simulation: the mode's target, arrival, battery. (A room of `sim.vehicle.RoverSim`.)"""

    def _simulate(self, dt_total: float) -> None:
        steps = max(1, math.ceil(dt_total / 0.02))
        dt = dt_total / steps
        for _ in range(steps):
            self._step(dt)

    def _step(self, dt: float) -> None:
        self.sim_time += dt
        self._boot()
        radius = self.param["WP_RADIUS"]
        target = None
        if self.mode == GUIDED and not self.guided_reached:
            target = self.target
        elif self.mode == RTL:
            target, radius = (0.0, 0.0), self.params.stop_radius
        elif self.mode == AUTO and not self.mission_done and 1 <= self.current < len(self.mission):
            item = self.mission[self.current]
            if item.command == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                self._set_mode(RTL)
                return
            if item.command != mav.MAV_CMD_NAV_WAYPOINT:
                self._advance()  # DO_ items and the like: nothing to drive
                return
            x, y = self.origin.from_geo((item.lat, item.lon))[0]
            target = (float(x), float(y))
        if not self.armed:
            target = None
        speed = self.param["WP_SPEED"] if self.param["WP_SPEED"] > 0 else self.param["CRUISE_SPEED"]
        limit = min(speed, self._fence_speed_limit()) if target is not None else math.inf
        arrived = self.body.step(self.params, dt, target, radius, limit)
        used = 1e-5 + 1e-4 * abs(self.body.speed)  # fraction per second
        self.battery = max(0.0, self.battery - used * dt)
        if self.mode == GUIDED and target is not None and (arrived or self._past_finish_line(target)):
            # ModeGuided::update: reached within WP_RADIUS (or past the finish line): tell
            # once, then stop there and stay in GUIDED
            self.guided_reached = True
            self._broadcast(self.enc.mission_item_reached_encode(0))
            log.info("guided target reached %.1f m from it",
                     math.hypot(target[0] - self.body.x, target[1] - self.body.y))
        if arrived and self.mode == AUTO:
            self._broadcast(self.enc.mission_item_reached_encode(self.current))
            log.info("mission item %d reached", self.current)
            self._advance()
        self._check_failsafes()

    def _past_finish_line(self, target: tuple[float, float]) -> bool:
        """Location::past_interval_finish_line: beyond the line through the target across the leg."""
        ox, oy = self.guided_origin
        lx, ly = target[0] - ox, target[1] - oy
        if lx == ly == 0.0:
            return True
        return (self.body.x - target[0]) * lx + (self.body.y - target[1]) * ly >= 0.0

    def _advance(self) -> None:
        if self.current + 1 < len(self.mission):
            self.current += 1
        else:
            self.mission_done = True
            self._text(None, mav.MAV_SEVERITY_INFO, "Mission Complete")
        self._send_cur()
