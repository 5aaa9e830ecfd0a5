"""The parameter protocol, as GCS_Param.cpp: PARAM_REQUEST_READ by name or index,
PARAM_REQUEST_LIST, PARAM_SET → PARAM_VALUE to every link; an unknown name gets PARAM_ERROR
(DOES_NOT_EXIST), never a value.
"""

from __future__ import annotations

import math

from sim import ardupilot as ap
from sim.vehicle.common import log, mav
from sim.vehicle.endpoints import _Client


class ParamProtocol:
    """PARAM_REQUEST_READ / _LIST, PARAM_SET, PARAM_ERROR. (A room of `sim.vehicle.RoverSim`.)"""

    def _param_value(self, name: str, index: int):
        return self.enc.param_value_encode(name.encode(), self.param[name],
                                           ap.PARAMETERS[name][1], len(self.param), index)

    def _param_error(self, client: _Client, msg, name: str, index: int, error: int) -> None:
        self._reply(client, self.enc.param_error_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), name.encode()[:16], index, error))

    def _on_param_request_read(self, client: _Client, msg) -> None:
        names = list(self.param)
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                self._param_error(client, msg, "", msg.param_index, mav.MAV_PARAM_ERROR_DOES_NOT_EXIST)
                return
            name = names[msg.param_index]
        else:
            name = msg.param_id
            if name not in self.param:  # this version answers PARAM_ERROR, not silence
                self._param_error(client, msg, name, -1, mav.MAV_PARAM_ERROR_DOES_NOT_EXIST)
                return
        self._reply(client, self._param_value(name, names.index(name)))

    def _on_param_request_list(self, client: _Client, msg) -> None:
        for index, name in enumerate(self.param):
            self._reply(client, self._param_value(name, index))

    def _on_param_set(self, client: _Client, msg) -> None:
        name = msg.param_id
        if name not in self.param:
            self._param_error(client, msg, name, -1, mav.MAV_PARAM_ERROR_DOES_NOT_EXIST)
            return
        if not math.isfinite(msg.param_value):
            self._param_error(client, msg, name, -1, mav.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)
            return
        self.param[name] = ap.param_value(name, msg.param_value)
        self._save_state()
        log.info("parameter %s = %g", name, self.param[name])
        self._broadcast(self._param_value(name, 65535))  # to every link, index -1 as uint16
