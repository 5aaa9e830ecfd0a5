"""What the ground-station service (`sightlink-gs serve`) says, and how to ask it.

The service's answers are too large for one radio frame, so they travel as *authenticated
JSON*: `TAG_SIZE` bytes of HMAC-SHA256(fleet key, context ‖ body), then the UTF-8 JSON body.

- Status (`FleetKeys.gs_status(station)`): the request is a fresh 16-byte nonce; the reply's
  tag covers nonce ‖ body, so a reply recorded earlier does not answer a new request.
- Decisions (`FleetKeys.gs_decisions(station)`): published; the tag covers the body, and the
  body carries the decision's number and wall time (a subscriber drops repeats by number).

The fleet key is the one every member holds (states, beacons): a rover could speak for the
service, an outsider cannot. Nothing here moves a vehicle; orders stay signed frames.
Complexity: O(body) per message.
"""

from __future__ import annotations

import hmac
import json
import os

from comms.auth import tag
from comms.codec import TAG_SIZE
from comms.transport import FleetKeys, Transport, TransportError
from planning.errors import SightlinkError

NONCE_SIZE = 16
#: largest JSON body read back (a fleet picture of a few hundred members fits easily)
MAX_BODY = 4 << 20


class StationError(SightlinkError):
    """The service did not answer, or its answer did not authenticate."""


def seal_json(key: bytes, value, context: bytes = b"") -> bytes:
    body = json.dumps(value, separators=(",", ":"), allow_nan=False).encode()
    return tag(key, context + body) + body


def open_json(key: bytes, payload: bytes, context: bytes = b""):
    """The JSON value in an authenticated payload; StationError if it does not authenticate."""
    if len(payload) < TAG_SIZE or len(payload) > MAX_BODY + TAG_SIZE:
        raise StationError(f"answer of {len(payload)} bytes is not authenticated JSON")
    mac, body = payload[:TAG_SIZE], payload[TAG_SIZE:]
    if not hmac.compare_digest(mac, tag(key, context + body)):
        raise StationError("answer does not authenticate under the fleet key")
    try:
        return json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StationError(f"answer is not JSON: {exc}") from None


async def ask_status(transport: Transport, keys: FleetKeys, station: int, key: bytes,
                     timeout: float = 3.0) -> dict:
    """The fleet picture of service `station`, checked under the fleet key `key`."""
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
            value = open_json(key, reply.payload, nonce)
        except StationError as exc:
            errors.append(str(exc))
            continue
        if isinstance(value, dict):
            return value
    raise StationError(f"the service's answer was refused: {errors[0] if errors else 'not an object'}")
