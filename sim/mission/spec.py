"""What a mission is: its parameters (`MissionSpec`), its built-in defaults, and the daemons'
rates that keep up with simulated time (`daemon_rates`). Pure values; O(1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from planning.errors import SightlinkError

FLEET = "mission"
#: unit ids are FIRST_UNIT, FIRST_UNIT + 1, ... (vehicles are 1..n, n <= 32); with camera sensing
#: a unit's id is its ArUco marker's, and DICT_4X4_50 has ids 0..49
FIRST_UNIT = 33
MAX_MARKER_ID = 49
STATION_ID = 0xFF00
TRANSPORTS = ("zenoh", "xbee", "both")
SENSINGS = ("geometry", "camera")
#: who repairs the network: nobody, the rovers themselves (the auction of Algorithm 5, the
#: ground station when no rover can help), or the ground station re-placing the whole fleet
#: (Algorithm 6) whenever the network is invalid; `proactive` is `local` whose rovers also move
#: before a unit leaves sight (its predicted exit comes sooner than a repair would)
POLICIES = ("none", "local", "central", "proactive")
#: the built-in mission: it finishes in under two minutes on a 2-core machine
DEFAULT = dict(world="urban", duration=120.0, speedup=4.0, seed=1, vehicles=4, units=4, mobility="nomadic",
               transport="zenoh", sensing="geometry", loss=0.0, range=60.0)


def rig_yaws(cameras: int) -> tuple[float, ...]:
    """Mount yaws (degrees from the heading) of a rover's camera rig of `cameras` spread evenly."""
    return tuple(360.0 * k / cameras for k in range(cameras))


def nmea_rate_hz(speedup: float) -> float:
    """NMEA epochs per simulated second of the units' gpsfake feeds: up to 8 a wall second."""
    return float(min(4.0, max(1.0, 8.0 / speedup)))

#: wall seconds a unit stands at its start before walking (gpsd, the unit daemons and then the
#: ground-station service, which compiles its placement first, come up meanwhile); the mission's
#: clock starts when they walk, or when the service answers if that is later — which shifts the
#: units' motion against the mission's start, so the lead leaves room for a loaded machine
LEAD_WALL_S = 25.0
#: wall seconds to wait for the fleet to come up
START_TIMEOUT_S = 90.0


@dataclass(frozen=True)
class MissionSpec:
    world: str = DEFAULT["world"]
    duration_s: float = DEFAULT["duration"]
    speedup: float = DEFAULT["speedup"]
    seed: int = DEFAULT["seed"]
    vehicles: int = DEFAULT["vehicles"]
    units: int = DEFAULT["units"]
    mobility: str = DEFAULT["mobility"]
    transport: str = DEFAULT["transport"]
    sensing: str = DEFAULT["sensing"]
    loss: float = DEFAULT["loss"]
    range_m: float | None = DEFAULT["range"]
    policy: str = "local"
    cameras: int = 1
    ardupilot: str | None = None
    ardupilot_defaults: str | None = None

    def __post_init__(self) -> None:
        def need(ok: bool, message: str) -> None:
            if not ok:
                raise SightlinkError(message)
        need(math.isfinite(self.duration_s) and 0 < self.duration_s <= 86_400, "--duration must be in (0, 86400] s")
        need(math.isfinite(self.speedup) and 0 < self.speedup <= 50, "--speedup must be in (0, 50]")
        need(1 <= self.vehicles <= 32, "--vehicles must be in 1..32")
        need(0 <= self.units <= 64, "--units must be in 0..64")
        need(self.transport in TRANSPORTS, f"--transport must be one of {', '.join(TRANSPORTS)}")
        need(self.policy in POLICIES, f"--policy must be one of {', '.join(POLICIES)}")
        need(self.sensing in SENSINGS, f"--sensing must be one of {', '.join(SENSINGS)}")
        need(1 <= self.cameras <= 8, "--cameras must be in 1..8")
        need(math.isfinite(self.loss) and 0 <= self.loss < 1, "--loss must be in [0, 1)")
        need(self.loss == 0 or self.transport != "zenoh", "--loss applies to the radio: use --transport xbee or both")
        need(self.range_m is None or (math.isfinite(self.range_m) and self.range_m > 0), "--range must be > 0")
        need(self.sensing != "camera" or FIRST_UNIT + self.units - 1 <= MAX_MARKER_ID,
             f"--sensing camera: marker ids go up to {MAX_MARKER_ID}, so at most {MAX_MARKER_ID - FIRST_UNIT + 1} units")
        need(self.mobility in ("random_waypoint", "nomadic") or self.mobility.endswith((".movements", ".movements.gz")),
             "--mobility must be random_waypoint, nomadic or a BonnMotion FILE.movements.gz (or .movements)")

    @property
    def repair(self) -> bool:
        """Does anybody repair the network?"""
        return self.policy != "none"

    @property
    def radio(self) -> bool:
        return self.transport in ("xbee", "both")

    @property
    def zenoh(self) -> bool:
        return self.transport in ("zenoh", "both")



def daemon_rates(speedup: float, radio: bool = False) -> dict[str, float]:
    """Wall-clock rates and periods of the daemons that keep up with simulated time.

    On a radio (`radio`) every member shares one channel: the rates are capped at what it
    carries for a small fleet (states and beacons at 2 Hz, a round a second, positions
    trusted for 3 s), so a sped-up radio mission reacts more slowly in simulated time rather
    than saturating the channel and seeing units flicker out of sight.
    """
    rates = {
        "state_rate_hz": float(min(10.0, 2.0 * speedup)),
        "beacon_rate_hz": float(min(10.0, 2.0 * speedup)),
        # what a rover sees is worked out often (geometry is cheap) and a change starts a round
        # soon: together they keep a rover's published validity within 2 s of the truth
        "sensing_period_s": float(max(0.1, 0.25 / speedup)),
        "validity_period_s": float(max(0.25, 1.0 / speedup)),
        "validity_min_gap_s": float(max(0.1, 0.25 / speedup)),
        "max_age_s": float(max(1.0, 3.0 / speedup)),
    }
    if radio:
        rates.update(state_rate_hz=min(rates["state_rate_hz"], 2.0),
                     beacon_rate_hz=min(rates["beacon_rate_hz"], 2.0),
                     validity_period_s=max(rates["validity_period_s"], 1.0),
                     validity_min_gap_s=max(rates["validity_min_gap_s"], 0.5),
                     max_age_s=max(rates["max_age_s"], 3.0))
    # a unit is left alone after a repair drive (`recovery.hold_off_s`) for 5 simulated seconds,
    # and at least the few rounds that see the winner's new position
    rates["hold_off_s"] = float(max(5.0 / speedup, 3 * rates["validity_period_s"]))
    # the lookahead's simulated seconds in the daemons' wall clock, and the simulator's top speed
    # (3 m/s) as the drive speed until drives are measured
    rates["recovery"] = {"dwell_s": 10.0 / speedup, "proactive_lead_s": 20.0 / speedup, "min_interval_s": 4.0 / speedup,
                         "drive_speed_m_s": 3.0 * speedup}
    return rates


def station_limits(spec: MissionSpec) -> dict[str, float | str]:
    """The ground-station service's [limits] for the mission's policy: what the rovers cannot
    fix falls to it under `local`, it places the whole fleet under `central`, it only watches
    under `none`. Its periods are wall-clock seconds, so `central`'s are scaled with the
    speed-up (a placement at most every 10 simulated seconds; drives taken at 2 m/s)."""
    limits: dict[str, float | str] = {"policy": {"none": "off", "local": "fallback", "central": "central",
                                                   "proactive": "fallback"}[spec.policy]}
    if spec.range_m is not None:
        limits["range_m"] = float(spec.range_m)
    if spec.policy == "central":
        limits.update(min_interval_s=float(max(1.0, 10.0 / spec.speedup)),
                      hold_off_s=float(max(0.5, 2.0 / spec.speedup)), drive_speed_mps=float(2.0 * spec.speedup))
    return limits
