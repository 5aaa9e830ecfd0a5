"""The daemon's drop counter lives in `comms.drops` (every receiver counts drops the same way)."""

from comms.drops import Drops

__all__ = ["Drops"]
