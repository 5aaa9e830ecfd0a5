"""`RoverSim`: the simulated autopilot, one class made of the rooms of `sim.vehicle`.

Every room is a set of methods over the one state `__init__` sets up here (ArduPilot's own
state is one vehicle too): endpoints, streams, commands, parameters, signing, storage,
fence, failsafe, missions and the body's motion.
"""

from __future__ import annotations

import math
import os
import random
import selectors
import socket
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from planning.errors import SightlinkError
from planning.world import Origin
from rover.autopilot import MissionItem
from sim import ardupilot as ap
from sim.vehicle.body import Bicycle, Motion, VehicleParams
from sim.vehicle.commands import Commands
from sim.vehicle.common import INITIALISING
from sim.vehicle.endpoints import Endpoints, _Client
from sim.vehicle.failsafe import Failsafe
from sim.vehicle.fence import Geofence
from sim.vehicle.missions import MissionProtocol
from sim.vehicle.params import ParamProtocol
from sim.vehicle.signing import Signing
from sim.vehicle.storage import Storage
from sim.vehicle.streams import Streams


class RoverSim(Endpoints, Streams, Commands, ParamProtocol, Signing, Storage, Geofence, Failsafe, MissionProtocol,
               Motion):
    """The simulated autopilot: vehicle model, modes, mission, and the MAVLink endpoints.

    `heading` is the initial compass heading in degrees (clockwise from north), the MAVLink
    edge's convention; the command line takes ENU yaw (`--yaw`) and converts.
    """

    def __init__(self, home: tuple[float, float, float], *, heading: float = 0.0,
                 speedup: float = 1.0, params: VehicleParams = VehicleParams(),
                 sysid: int = 1, drop_rate: float = 0.0, seed: int = 0,
                 arm_delay: float = 0.0, battery: float = 100.0, boot_time: float = 0.0,
                 param_values: dict[str, float] | None = None, state_path: str | None = None,
                 one_client: bool = False):
        self.home = home
        self.one_client = one_client
        self.origin = Origin(*home)  # the local frame is centred on home
        self.params = params
        self.speedup = speedup
        self.sysid = sysid
        self.drop_rate = drop_rate
        self.rng = random.Random(seed)
        self.arm_delay = arm_delay
        self.body = Bicycle(heading=math.radians(heading % 360.0))
        self.boot_time = boot_time
        self.mode = INITIALISING
        self.armed = False
        self.param = {name: ap.param_value(name, v) for name, (v, _) in ap.PARAMETERS.items()}
        self.param["MAV_SYSID"] = float(sysid)
        self.param["WP_RADIUS"] = params.wp_radius
        for name, value in (param_values or {}).items():
            if name not in self.param:
                raise SightlinkError(f"unknown parameter {name!r}")
            self.param[name] = ap.param_value(name, value)
        self.fence_items: list = []   # MISSION_ITEM_INT as uploaded with mission type FENCE
        self.fence = ap.Fence()
        self.fence_breached = False
        self.guided_origin = (0.0, 0.0)
        self.guided_reached = False
        self.gcs_seen: float | None = None  # sim time of the last heartbeat from MAV_GCS_SYSID
        self.failsafe_since: float | None = None
        self.failsafe_triggered = False
        self.signing_key: bytes | None = None
        self._signing_timestamp = 0
        self._fence_rx: dict | None = None
        self._pending: list = []  # messages that came while INITIALISING
        self.battery = battery / 100.0
        self.sim_time = 0.0
        # UTC as ArduPilot SITL keeps it: the wall clock when the simulation started, plus
        # simulated time (SYSTEM_TIME.time_unix_usec runs `speedup` times faster than the wall)
        self.utc_start = time.time()
        self.target: tuple[float, float] | None = None  # GUIDED target, local metres
        self.mission: list[MissionItem] = []
        self.current = 0
        self.mission_done = False
        self._rx: dict | None = None          # upload in progress
        self._last_upload: tuple | None = None  # (client, count) of the last finished upload
        self.dropped = 0   # mission messages lost on purpose (--drop-rate)
        self.rejected = 0  # messages that could not be handled
        self.enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.state_path = state_path
        if state_path is not None and os.path.exists(state_path):
            self._load_state(state_path)
        self._boot()
        self.sel = selectors.DefaultSelector()
        self.clients: list[_Client] = []
        self.listeners: list[tuple[str, socket.socket]] = []
        self._running = True
        self._heartbeat_now = False
