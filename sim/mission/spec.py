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

#: wall seconds a unit stands at its start before walking (its gpsd feed starts first; the rover
#: daemons, the unit daemons and then the ground-station service, which compiles its placement
#: first, come up meanwhile); the mission's clock starts when they walk, or when the service
#: answers if that is later — which shifts the units' motion against the mission's start (the
#: truth follows the gpsd clocks either way), so the lead leaves room for a loaded machine:
#: measured on 2 cores, the service answering 6.4 s after the feeds started when idle and 7.6 s
#: beside a two-process CPU hog
LEAD_WALL_S = 8.0
#: the simulators' GCS failsafe is on, as on a fielded rover: a daemon whose heartbeats stop
#: (one a simulated second, `rover.daemon.open_autopilot`) has its vehicle held by the autopilot
FAILSAFE = {"FS_GCS_ENABLE": 1}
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
    #: the campaign's best on 20 seeds of the default mission (README, "Many missions")
    policy: str = "proactive"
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
    """Rates and periods of the daemons, in simulated seconds (the fleet's clock, `comms.clock`).

    Every daemon reads the simulation's time, so the protocol's constants are the same at any
    speed-up and the mission's outcome does not depend on it. They are chosen so that a
    daemon keeps up at 4x on a busy 2-core machine (a validity round's budget of 1.5 s is
    0.375 wall s there, the bidding window 1.5 wall s); at 10x the planner gets fewer than its
    iterations and bids come late.

    On a radio (`radio`) every member shares one channel, which the emulator carries in wall
    time: states and beacons are capped at 2 a wall second, a round a wall second, positions
    trusted for 3 wall seconds, so a sped-up radio mission reacts more slowly in simulated time
    rather than saturating the channel (its outcome does depend on the speed-up).
    """
    rates = {
        "state_rate_hz": 2.0,
        "beacon_rate_hz": 2.0,
        # what a rover sees is worked out often (geometry is cheap) and a change starts a round
        # soon: together they keep a rover's published validity within 2 s of the truth
        "sensing_period_s": 0.25,
        "validity_period_s": 1.0,
        "validity_min_gap_s": 0.25,
        # a position heard is trusted this long: two states or beacons may be missed
        "max_age_s": 1.0,
        "budget_ms": 1500,
        "retry_ms": 300,
        # the bidding window is a bound: the auctioneer decides once every rover has bid, and a
        # bid's planning is bounded by work (`iterations`) as well as by time, so the bids are
        # the same at any speed-up where the window leaves the planner its iterations (RRT* here:
        # 1-4 wall ms an iteration on a busy 2-core machine; 6 s is 1.5 wall s at 4x)
        "bid_ms": 6000,
        "answer_ms": 1500,
        "plan_time_s": 5.0,
        "iterations": 400,
        # a unit is left alone after a repair drive for the few rounds that see the winner's new position
        "hold_off_s": 3.0,
    }
    # no periodic task more often than the machine carries: 10 states a wall second, sensing
    # every 50 wall ms (above 5x the simulated rates fall; a position is then trusted for two
    # states, so at 10x a "valid" may lag the truth by more than 2 s)
    wall_hz = 10.0 / speedup
    rates.update(state_rate_hz=min(rates["state_rate_hz"], wall_hz),
                 beacon_rate_hz=min(rates["beacon_rate_hz"], wall_hz),
                 sensing_period_s=max(rates["sensing_period_s"], 0.05 * speedup),
                 validity_min_gap_s=max(rates["validity_min_gap_s"], 0.05 * speedup))
    rates["max_age_s"] = max(rates["max_age_s"], 2.0 / rates["state_rate_hz"])
    if radio:
        rates.update(state_rate_hz=min(rates["state_rate_hz"], 2.0 / speedup),
                     beacon_rate_hz=min(rates["beacon_rate_hz"], 2.0 / speedup),
                     validity_period_s=max(rates["validity_period_s"], 1.0 * speedup),
                     validity_min_gap_s=max(rates["validity_min_gap_s"], 0.5 * speedup),
                     # two beacons apart, no more: a unit that walked out of a line-of-sight
                     # radio's reach is not believed in sight for longer
                     max_age_s=max(rates["max_age_s"], 2.0 / min(rates["beacon_rate_hz"], 2.0 / speedup)),
                     hold_off_s=max(rates["hold_off_s"], 3.0 * speedup),
                     # a round and an auction as long as they last on the channel (wall time)
                     budget_ms=min(0xFFFF, max(rates["budget_ms"], round(1500 * speedup))),
                     retry_ms=min(0xFFFF, max(rates["retry_ms"], round(250 * speedup))),
                     bid_ms=min(0xFFFF, max(rates["bid_ms"], round(1500 * speedup))),
                     answer_ms=min(0xFFFF, max(rates["answer_ms"], round(1200 * speedup))))
        rates["plan_time_s"] = min(max(rates["plan_time_s"], 1.0 * speedup), 0.8 * rates["bid_ms"] / 1000)
    # a "valid" goes out only while what it rests on is fresh: a position at most max_age_s old,
    # seen at most a sensing period ago, gathered by a round of at most this: 2 s in all
    rates["valid_within_s"] = max(0.2, 2.0 - rates["max_age_s"] - rates["sensing_period_s"] - 0.1)
    # the lookahead's constants (simulated seconds: the fleet's clock), and the simulator's top
    # speed (3 m/s) as the drive speed until drives are measured
    rates["recovery"] = {"dwell_s": 10.0, "proactive_lead_s": 20.0, "min_interval_s": 4.0, "drive_speed_m_s": 3.0}
    return rates


def station_limits(spec: MissionSpec) -> dict[str, float | str]:
    """The ground-station service's [limits] for the mission's policy: what the rovers cannot
    fix falls to it under `local`, it places the whole fleet under `central`, it only watches
    under `none`. Its periods are the fleet's clock's, simulated seconds (`comms.clock`): under
    `central` a placement at most every 10 s, drives taken at 2 m/s."""
    limits: dict[str, float | str] = {"policy": {"none": "off", "local": "fallback", "central": "central",
                                                   "proactive": "fallback"}[spec.policy]}
    if spec.range_m is not None:
        limits["range_m"] = float(spec.range_m)
    if spec.policy == "central":
        limits.update(min_interval_s=10.0, hold_off_s=2.0, drive_speed_mps=2.0)
    return limits
