"""What every frame body shares: its errors, its bounds and the checks of its fields.

An encoder raises `CodecError` for a value its field cannot carry; a decoder returns a
`Rejection` (never raises) for bytes that are not a valid body. O(1) per field.
"""

from __future__ import annotations

import enum
import math
import operator
from dataclasses import dataclass

#: largest body of a frame, bytes (see `comms.codec`)
MAX_BODY = 40
#: largest coordinate magnitude a frame may carry, metres (a receiver that knows the world
#: checks its extent too: `comms.auth.Extent`)
MAX_COORD_M = 1e6
#: longest path cost a bid or award may carry, metres
MAX_COST_M = 1e5

_F32_MAX = 3.4028234663852886e38


class CodecError(ValueError):
    """A message that cannot be encoded (a value out of its field's range)."""


class RejectReason(enum.Enum):
    TRUNCATED = "truncated"
    OVERSIZE = "oversize"
    WRONG_VERSION = "wrong version"
    UNKNOWN_TYPE = "unknown type"
    BAD_BYTES = "bad bytes"
    BAD_SIGNATURE = "bad signature"
    NOT_PERMITTED = "not permitted"  # the signer may not say this (role, or speaking for another)
    OUT_OF_RANGE = "out of range"  # a value outside the world the receiver knows
    UNEXPECTED = "unexpected message"  # authentic, but not what this stream carries
    FUTURE = "future"  # stamped further ahead than the clocks may disagree
    REPLAY = "replay"
    STALE = "stale"


@dataclass(frozen=True)
class Rejection:
    """Why a frame was dropped; callers count these by `reason`."""

    reason: RejectReason
    detail: str = ""


# ---------------------------------------------------------------- encoding: raise CodecError


def check_uint(value: int, bits: int, what: str, hi: int | None = None) -> int:
    """`value` as an int that fits `bits` unsigned bits (and is at most `hi`)."""
    top = (1 << bits) - 1 if hi is None else hi
    try:
        number = operator.index(value)
    except TypeError:
        raise CodecError(f"{what} must be an integer, got {value!r}") from None
    if not 0 <= number <= top:
        raise CodecError(f"{what} must be in 0..{top}, got {value!r}")
    return number


def finite(value: float, what: str) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise CodecError(f"{what} must be finite, got {value!r}")
    return value


def f32(value: float, what: str) -> float:
    """`value`, finite and within a float32's range."""
    value = finite(value, what)
    if abs(value) > _F32_MAX:
        raise CodecError(f"{what} does not fit a float32: {value!r}")
    return value


def coord(value: float, what: str) -> float:
    """A coordinate: a float32 within MAX_COORD_M of the origin."""
    value = f32(value, what)
    if abs(value) > MAX_COORD_M:
        raise CodecError(f"{what} = {value!r} is beyond {MAX_COORD_M:g} m from the origin")
    return value


# ---------------------------------------------------------------- decoding: return a Rejection


def all_finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def coords_ok(*values: float) -> bool:
    """Finite, and within MAX_COORD_M of the origin (a world of a few kilometres is typical)."""
    return all(math.isfinite(v) and abs(v) <= MAX_COORD_M for v in values)


def cost_ok(value: float) -> bool:
    return math.isfinite(value) and 0 <= value <= MAX_COST_M


def bad(detail: str) -> Rejection:
    return Rejection(RejectReason.BAD_BYTES, detail)


def need(body: bytes, size: int, what: str, exact: bool = True) -> Rejection | None:
    """Why `body` is too short for `size` bytes (or, `exact`, not that long), else None."""
    if len(body) < size:
        return Rejection(RejectReason.TRUNCATED, f"{what}: {len(body)} bytes, needs {size}")
    if exact and len(body) != size:
        return bad(f"{what}: {len(body)} bytes, expected {size}")
    return None
