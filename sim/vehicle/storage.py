"""What ArduPilot keeps across a reboot: parameters, signing key, fence and mission, in one
JSON file (`--state`), written whole and renamed into place.
"""

from __future__ import annotations

import dataclasses
import json
import os

from planning.errors import SightlinkError
from rover.autopilot import MissionItem


class Storage:
    """Saving and loading the autopilot's storage. (A room of `sim.vehicle.RoverSim`.)"""

    def _save_state(self) -> None:
        if self.state_path is None:
            return
        state = {"params": self.param, "fence": self.fence_items,
                 "signing_key": self.signing_key.hex() if self.signing_key else None,
                 "signing_timestamp": self._signing_timestamp,
                 "mission": [dataclasses.astuple(it) for it in self.mission]}
        tmp = self.state_path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(state, f)
        os.replace(tmp, self.state_path)

    def _load_state(self, path: str) -> None:
        try:
            with open(path) as f:
                state = json.load(f)
            params = {k: float(v) for k, v in state["params"].items() if k in self.param}
            fence = [tuple(item) for item in state["fence"]]
            mission = [MissionItem(*item) for item in state["mission"]]
            key = bytes.fromhex(state["signing_key"]) if state["signing_key"] else None
            stamp = int(state["signing_timestamp"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise SightlinkError(f"--state {path}: not a state file this simulator wrote ({exc})") from None
        self.param.update(params)
        self.mission, self.current = mission, 1 if len(mission) > 1 else 0
        self.signing_key, self._signing_timestamp = key, stamp
        self._apply_signing(self.enc)
        path, self.state_path = self.state_path, None  # loading is not a change to save
        if not self._set_fence(fence):
            raise SightlinkError(f"--state {path}: the fence in it is broken")
        self.state_path = path
