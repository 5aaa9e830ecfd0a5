"""`sightlink-sim vehicle`: a MAVLink 2 rover that stands in for ArduPilot Rover SITL.

`RoverSim` (`sim.vehicle.core`) is one simulated autopilot made of rooms, each a module
with one job over the vehicle's one state, the way `rover.autopilot` has one service per
job behind its facade: `endpoints` (sockets, clients, the main loop, sending), `streams`
(HEARTBEAT, telemetry, STATUSTEXT), `commands` (boot, modes, arming, COMMAND_LONG, GUIDED
targets, dispatch), `params`, `signing`, `storage` (`--state`), `fence`, `failsafe`,
`missions` (the mission protocol), `body` (the bicycle model and the simulation step), and
`cli` (the subcommand). Import from here: `from sim.vehicle import RoverSim`.

The vehicle is a kinematic bicycle (wheelbase L, steering limit, maximum speed,
acceleration and turn rate) driven by a simple controller toward the current target: steer
in proportion to the bearing error, slow down for large errors and near the target, and
drive straight when the target lies inside the minimum turning circle (so it never orbits).
Each simulation step is O(fence vertices); the daemon's tests all run on it.

It copies ArduPilot Rover (4.8-dev, with SITL's rover.parm) where the product depends on it;
the values and rules are ArduPilot's own (sim/ardupilot.py says where each comes from):
- Boot: mode INITIALISING (16) for `--boot-time` simulated seconds, messages received
  meanwhile handled after it, then INITIAL_MODE (MANUAL). Arming in a mode that needs a
  position (GUIDED, AUTO, RTL; not MANUAL or HOLD) is refused with "Arm: Need Position
  Estimate" until `--arm-delay` simulated seconds (the EKF's wait for GPS), unless forced;
  EKF_STATUS_REPORT shows when the estimate is there.
- HEARTBEAT at 1 Hz (and at once after a mode or arming change). Streams per link at
  1 Hz until REQUEST_DATA_STREAM or MAV_CMD_SET_MESSAGE_INTERVAL asks otherwise:
  SYS_STATUS, MISSION_CURRENT, GPS_RAW_INT, FENCE_STATUS, GLOBAL_POSITION_INT, ATTITUDE,
  VFR_HUD, EKF_STATUS_REPORT, SYSTEM_TIME. All rates, like every time here, are simulated
  time, as in SITL, whose clock is the simulation's: SYSTEM_TIME's `time_boot_ms` counts
  simulated milliseconds since start and its `time_unix_usec` is the wall clock at start plus
  simulated time (SITL's GPS time), so both run `--speedup` times faster than the wall.
- Parameters (PARAM_REQUEST_READ by name or index, PARAM_REQUEST_LIST, PARAM_SET →
  PARAM_VALUE to every link): WP_RADIUS, WP_SPEED, CRUISE_SPEED, FS_*, MAV_GCS_SYSID,
  FENCE_*, AVOID_* …; an unknown name gets PARAM_ERROR (DOES_NOT_EXIST), never a value.
- GUIDED: SET_POSITION_TARGET_GLOBAL_INT (position type mask, GUIDED only, else ignored).
  The target counts as reached within WP_RADIUS or past the finish line through it; then
  MISSION_ITEM_REACHED(0), the vehicle stops there and stays in GUIDED, so a short order
  that needs a turn stops short, as the real one does.
- Fence: polygon inclusion/exclusion and circles uploaded over the mission protocol with
  mission type FENCE (and downloadable), active with FENCE_ENABLE (plus the FENCE_RADIUS
  circle when FENCE_TYPE has it). Simple avoidance (AVOID_ENABLE bit 0) slows the vehicle
  to stop FENCE_MARGIN short of the fence ahead, so a GUIDED target outside is never
  reached; a breach while armed takes FENCE_ACTION (RTL, else HOLD; no SmartRTL here).
- GCS failsafe: with FS_GCS_ENABLE, once heartbeats from MAV_GCS_SYSID (seen at least
  once) stop for FS_GCS_TIMEOUT, and FS_TIMEOUT more, "GCS Failsafe" and FS_ACTION
  (HOLD by default); not from HOLD or RTL; "GCS Failsafe Cleared" when they come back.
- MAVLink 2 signing: SETUP_SIGNING (refused while armed) sets the key for every link;
  from then on unsigned or badly signed messages are dropped (except RADIO_STATUS), and
  everything sent is signed. ArduPilot also takes unsigned messages on SERIAL0, its USB
  port; this simulator has no such port.
- COMMAND_LONG → COMMAND_ACK: DO_SET_MODE (unknown mode, or AUTO without a mission →
  FAILED), COMPONENT_ARM_DISARM, NAV_RETURN_TO_LAUNCH, MISSION_START,
  DO_SET_MISSION_CURRENT, SET_MESSAGE_INTERVAL; anything else → UNSUPPORTED. SET_MODE too.
- The mission protocol, server side: MISSION_COUNT → MISSION_REQUEST_INT … → MISSION_ACK
  (re-requests after a silence; a duplicate item is answered with the next request),
  MISSION_REQUEST_LIST download, MISSION_CLEAR_ALL, MISSION_SET_CURRENT. Item 0 is home.
  AUTO drives the NAV_WAYPOINT items from seq 1 (each reached within WP_RADIUS), sending
  MISSION_ITEM_REACHED and MISSION_CURRENT; at the end it stops. HOLD stops; RTL drives
  home and stops there.
- `--drop-rate P --seed S` drops each mission-protocol message (both directions) with
  probability P from a seeded generator: the lossy serial link uploads must survive.

It listens on 127.0.0.1 only: TCP (several clients at once; each reply goes to the client
that asked, telemetry to all), optionally UDP (clients are learned from what they send), or
TCP sockets inherited already listening (`--listen-fd`, so a test harness keeps the port
across a restart). With `--one-client` each TCP port serves one client at a time, as
ArduPilot SITL's serial ports do: a second client is connected (the kernel completes its
handshake) but neither heard nor answered until the first has left. SIGTERM or SIGINT stops it cleanly with status 0.
"""

from __future__ import annotations

from sim.vehicle.body import Bicycle, VehicleParams
from sim.vehicle.cli import register, run_vehicle
from sim.vehicle.common import (ARMS_WITHOUT_POSITION, AUTO, GUIDED, HOLD, INITIALISING, MANUAL, MISSION_MESSAGES,
                                MODES, RTL, UNSIGNED_OK, mav, mavlink)
from sim.vehicle.core import RoverSim
from sim.vehicle.endpoints import _Client

__all__ = ["ARMS_WITHOUT_POSITION", "AUTO", "Bicycle", "GUIDED", "HOLD", "INITIALISING", "MANUAL", "MISSION_MESSAGES",
           "MODES", "RTL", "RoverSim", "UNSIGNED_OK", "VehicleParams", "_Client", "mav", "mavlink", "register",
           "run_vehicle"]
