"""Bodies of the vehicle state (type 1) and the unit beacon (type 2).

    VehicleState  <H f f H B B B H I B H B B B + u16 ids    27 + 2·6 = 39 bytes
    UnitBeacon    <H f f B [H B]                          11 bytes, 14 with accuracy and fix mode

Field meanings are in `comms.codec`'s docstring. Every value is checked both ways; one
encoding per state (an unknown position is all zero bytes). O(body) per message.
"""

from __future__ import annotations

import struct

from comms.messages import Link, Mode, UnitBeacon, VehicleState
from comms.wire.fields import (
    CodecError, MAX_COORD_M, Rejection, bad, check_uint, coord, coords_ok, finite, need,
)
from comms.wire.registry import BodyCodec

#: seen vehicles and units a state carries at most
MAX_SEEN = 6

_STATE = struct.Struct("<HffHBBBHIBHBBB")
_BEACON = struct.Struct("<HffB")
_BEACON_EXTRA = struct.Struct("<HB")


def _encode_state(m: VehicleState) -> bytes:
    seen = tuple(m.seen_vehicles) + tuple(m.seen_units)
    if len(seen) > MAX_SEEN:
        raise CodecError(f"at most {MAX_SEEN} seen vehicles and units fit a frame, got {len(seen)}")
    for i in seen:
        check_uint(i, 16, "seen id")
    check_uint(m.vehicle_id, 16, "vehicle id")
    check_uint(int(m.links), 5, "links")
    battery = 255 if m.battery_pct is None else check_uint(int(m.battery_pct), 8, "battery", hi=100)
    voltage = 0xFFFF if m.voltage is None else round(finite(m.voltage, "voltage") * 100)
    check_uint(voltage, 16, "voltage")
    yaw = 0xFFFF if m.yaw_deg is None else round(finite(m.yaw_deg, "yaw") % 360.0 * 100) % 36000
    check_uint(m.order_id, 32, "order id")
    known = m.x is not None and m.y is not None
    x, y = (coord(m.x, "x"), coord(m.y, "y")) if known else (0.0, 0.0)
    flags = int(bool(m.armed)) | (int(m.links) << 1) | (int(known) << 6) | (int(m.armed is not None) << 7)
    return _STATE.pack(
        m.vehicle_id, x, y, yaw, int(Mode(m.mode)), flags, battery,
        voltage, m.order_id, min(int(m.autopilot_link_losses), 255), min(int(m.rejected), 0xFFFF),
        (len(m.seen_vehicles) << 4) | len(m.seen_units), _age(m.position_age_s), _age(m.heartbeat_age_s),
    ) + struct.pack(f"<{len(seen)}H", *seen)


def _age(seconds: float | None) -> int:
    if seconds is None:
        return 255
    return min(254, max(0, round(finite(seconds, "age") * 10)))


def _encode_beacon(m: UnitBeacon) -> bytes:
    check_uint(m.unit_id, 16, "unit id")
    check_uint(m.fix, 8, "fix")
    body = _BEACON.pack(m.unit_id, coord(m.x, "x"), coord(m.y, "y"), m.fix)
    if m.accuracy_m is None and m.fix_mode == 0:
        return body
    check_uint(m.fix_mode, 8, "fix mode", hi=3)
    accuracy = 0xFFFF if m.accuracy_m is None else min(round(finite(m.accuracy_m, "accuracy") * 100), 0xFFFE)
    if accuracy < 0:
        raise CodecError(f"accuracy must be >= 0, got {m.accuracy_m!r}")
    return body + _BEACON_EXTRA.pack(accuracy, m.fix_mode)


def _decode_state(body: bytes) -> VehicleState | Rejection:
    if (r := need(body, _STATE.size, "vehicle state", exact=False)) is not None:
        return r
    (vid, x, y, yaw, mode, flags, battery, voltage, order, reconnects, rejected,
     counts, position_age, heartbeat_age) = _STATE.unpack_from(body)
    n_vehicles, n_units = counts >> 4, counts & 0xF
    if (r := need(body, _STATE.size + 2 * (n_vehicles + n_units), "vehicle state")) is not None:
        return r
    if n_vehicles + n_units > MAX_SEEN or not coords_ok(x, y) or 36000 <= yaw < 0xFFFF \
            or mode not in Mode._value2member_map_ or battery > 100 and battery != 255:
        return bad("vehicle state: field out of range")
    known = bool(flags & 0x40)
    # one encoding per state: an unknown position is all zero bytes, armed needs its known bit
    if not known and body[2:10] != bytes(8) or flags & 1 and not flags & 0x80:
        return bad("vehicle state: a field set that its flags call unknown")
    ids = struct.unpack_from(f"<{n_vehicles + n_units}H", body, _STATE.size)
    return VehicleState(
        vehicle_id=vid, x=x if known else None, y=y if known else None,
        yaw_deg=None if yaw == 0xFFFF else yaw / 100.0, mode=Mode(mode),
        armed=bool(flags & 1) if flags & 0x80 else None,
        position_age_s=None if position_age == 255 else position_age / 10.0,
        heartbeat_age_s=None if heartbeat_age == 255 else heartbeat_age / 10.0,
        battery_pct=None if battery == 255 else battery,
        voltage=None if voltage == 0xFFFF else voltage / 100.0, links=Link((flags >> 1) & 0x1F),
        order_id=order, autopilot_link_losses=reconnects, rejected=rejected,
        seen_vehicles=ids[:n_vehicles], seen_units=ids[n_vehicles:],
    )


def _decode_beacon(body: bytes) -> UnitBeacon | Rejection:
    if len(body) != _BEACON.size + _BEACON_EXTRA.size and (r := need(body, _BEACON.size, "unit beacon")):
        return r
    uid, x, y, fix = _BEACON.unpack_from(body)
    if not coords_ok(x, y):
        return bad(f"unit beacon: position ({x:g}, {y:g}) not finite or beyond {MAX_COORD_M:g} m")
    if len(body) == _BEACON.size:
        return UnitBeacon(uid, x, y, fix)
    accuracy, fix_mode = _BEACON_EXTRA.unpack_from(body, _BEACON.size)
    if fix_mode > 3:
        return bad(f"unit beacon: fix mode {fix_mode}")
    return UnitBeacon(uid, x, y, fix, None if accuracy == 0xFFFF else accuracy / 100.0, fix_mode)


CODECS = (BodyCodec(1, VehicleState, _encode_state, _decode_state),
          BodyCodec(2, UnitBeacon, _encode_beacon, _decode_beacon))
