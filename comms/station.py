"""What the ground-station service (`sightlink-gs serve`) and the rovers say as JSON, and how to ask.

Answers and decisions too large for one radio frame travel as *signed JSON*: the signer's id
(2 bytes, little-endian), `SIG_SIZE` = 64 bytes of Ed25519 signature by that member over
domain ‖ id ‖ context ‖ body, then the UTF-8 JSON body (`comms.auth`: each member signs as
itself, and the reader checks the signer's role in the roster).

- Status (`FleetKeys.gs_status(station)`): the request is a fresh 16-byte nonce; the reply's
  signature covers nonce ‖ body, so a reply recorded earlier does not answer a new request,
  and only the ground station `station` itself can sign it: no rover or unit can answer for
  the service.
- Decisions (`FleetKeys.gs_decisions(station)`), signed by the ground station, and a rover's
  repair decisions (`FleetKeys.repair(vehicle)`), signed by that rover: published; the
  signature covers the body, which carries the decision's number and wall time (a
  subscriber drops repeats by number).

Nothing here moves a vehicle; orders stay signed frames. Complexity: O(body) per message.
"""

from __future__ import annotations

import json
import os

from cryptography.exceptions import InvalidSignature

from comms.auth import AnyRoster, Credentials, Role, Signer, roster_of
from comms.codec import SIG_SIZE
from comms.transport import FleetKeys, Transport, TransportError
from planning.errors import SightlinkError

NONCE_SIZE = 16
#: largest JSON body read back (a fleet picture of a few hundred members fits easily)
MAX_BODY = 4 << 20


class StationError(SightlinkError):
    """The service did not answer, or its answer did not authenticate."""


_DOMAIN = b"sightlink json v1\0"
_HEAD = 2 + SIG_SIZE


def seal_json(signer: Signer, value, context: bytes = b"") -> bytes:
    """`value` as JSON, signed by `signer`'s member."""
    body = json.dumps(value, separators=(",", ":"), allow_nan=False).encode()
    ident = signer.sender.to_bytes(2, "little")
    return ident + signer.sign(_DOMAIN + ident + context + body) + body


def open_json(roster: AnyRoster | Credentials | bytes, payload: bytes, context: bytes = b"",
              signer: int | None = None, role: Role = Role.GROUND_STATION):
    """The JSON value in a signed payload, with its signer's id: (value, id).

    Only a member of `role` (and, if given, member `signer`) may have signed it; StationError
    otherwise, or if the signature does not verify."""
    if len(payload) < _HEAD or len(payload) > MAX_BODY + _HEAD:
        raise StationError(f"answer of {len(payload)} bytes is not signed JSON")
    ident, signature, body = int.from_bytes(payload[:2], "little"), payload[2:_HEAD], payload[_HEAD:]
    if signer is not None and ident != signer:
        raise StationError(f"signed by member {ident}, not by {signer}")
    key = roster_of(roster).public_key(ident, role)
    if key is None:
        raise StationError(f"member {ident} is no {role.value} of the roster")
    try:
        key.verify(signature, _DOMAIN + payload[:2] + context + body)
    except InvalidSignature:
        raise StationError(f"answer does not verify under member {ident}'s key") from None
    try:
        return json.loads(body), ident
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StationError(f"answer is not JSON: {exc}") from None


async def ask_status(transport: Transport, keys: FleetKeys, station: int, roster: AnyRoster | Credentials | bytes,
                     timeout: float = 3.0) -> dict:
    """The fleet picture of service `station`, signed by that ground station itself."""
    nonce = os.urandom(NONCE_SIZE)
    try:
        replies = await transport.request(keys.gs_status(station), nonce, timeout)
    except TransportError as exc:
        raise StationError(f"status request failed: {exc}") from None
    if not replies:
        raise StationError(f"no ground-station service answered on {keys.gs_status(station)} within {timeout:g} s")
    errors = []
    for reply in replies:
        if not reply.ok:
            errors.append(reply.payload.decode("utf-8", "replace"))
            continue
        try:
            value, _ = open_json(roster, reply.payload, nonce, signer=station)
        except StationError as exc:
            errors.append(str(exc))
            continue
        if isinstance(value, dict):
            return value
    raise StationError(f"the service's answer was refused: {errors[0] if errors else 'not an object'}")
