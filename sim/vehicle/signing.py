"""MAVLink 2 signing, as GCS_Signing.cpp: SETUP_SIGNING (refused while armed) sets the key for
every link; from then on unsigned or badly signed messages are dropped (except RADIO_STATUS)
and everything sent is signed.
"""

from __future__ import annotations

from sim.vehicle.common import UNSIGNED_OK, log, mav
from sim.vehicle.endpoints import _Client


class Signing:
    """SETUP_SIGNING and the signing state of every parser. (A room of `sim.vehicle.RoverSim`.)"""

    def _setup_signing(self, client: _Client, msg) -> None:
        if self.armed:
            self._text(None, mav.MAV_SEVERITY_WARNING, "ERROR: Won't setup signing when armed")
            return
        key = bytes(msg.secret_key)
        self.signing_key = None if not any(key) and msg.initial_timestamp == 0 else key
        self._signing_timestamp = msg.initial_timestamp
        for parser in [self.enc] + [c.parser for c in self.clients]:
            self._apply_signing(parser)
        log.info("signing %s", "on" if self.signing_key else "off")
        self._save_state()

    def _apply_signing(self, parser) -> None:
        sig = parser.signing
        if self.signing_key is None:
            sig.secret_key, sig.sign_outgoing, sig.allow_unsigned_callback = None, False, None
            return
        sig.secret_key = self.signing_key
        sig.sign_outgoing = True
        sig.link_id = 0
        sig.timestamp = max(sig.timestamp, self._signing_timestamp)
        sig.allow_unsigned_callback = lambda _mav, msg_id: msg_id in UNSIGNED_OK
