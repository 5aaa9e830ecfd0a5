"""What every fleet daemon's configuration file is checked with, kept once.

The rover, the unit and the ground-station service each read one TOML file and report the
first problem as one line naming the file and the key ("<file>: <section>.<key>: ..."),
which the command line prints before exiting with status 2. The checks of a value are the
same in every daemon, so they live here and a daemon adds only its own table of keys:

- numbers are finite, positive (or non-negative where zero means something) and within
  bounds that make sense for what they count; rates are at least `MIN_RATE_HZ` (one message
  in 100 s: below that a rate is a typo, and its period overflows the clock's arithmetic);
  intervals at most `MAX_INTERVAL_S` unless the caller says otherwise;
- ports are in 1..65535, in `host:port` endpoints too;
- a directory the daemon will write to is a directory, or does not exist yet below one
  (never a regular file, a FIFO or a device).

Every check takes the caller's `fail(key, message)`, which builds the exception, so the
words and the file name come out alike whoever asks. O(1) per value.
"""

from __future__ import annotations

import math
import os
import stat
from collections.abc import Callable, Sequence
from typing import Any

#: builds the exception for a bad key: fail(key, message)
Fail = Callable[[str, str], Exception]

#: lowest rate accepted for anything a daemon sends or samples periodically
MIN_RATE_HZ = 0.01
#: longest interval accepted where the caller gives no bound of its own (one day)
MAX_INTERVAL_S = 86400.0


def number(value: Any, key: str, fail: Fail, *, zero: bool = False, lo: float | None = None,
           hi: float | None = None) -> int | float:
    """`value` if it is a finite number, > 0 (>= 0 with `zero`), and within [`lo`, `hi`]."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise fail(key, f"expected a number, got {value!r}")
    if (isinstance(value, float) and not math.isfinite(value)) or value < 0 or (value == 0 and not zero):
        raise fail(key, f"must be {'>= 0' if zero else '> 0'}, got {value!r}")
    if lo is not None and value < lo:
        raise fail(key, f"at least {lo:g}, got {value!r}")
    if hi is not None and value > hi:
        raise fail(key, f"at most {hi:g}, got {value!r}")
    return value


def rate(value: Any, key: str, fail: Fail, *, hi: float, lo: float = MIN_RATE_HZ) -> float:
    """A rate in Hz within [`lo`, `hi`]."""
    if isinstance(value, (int, float)) and not isinstance(value, bool) and 0 < value < lo:
        raise fail(key, f"at least {lo:g} Hz (one every {1 / lo:g} s), got {value!r}")
    return float(number(value, key, fail, hi=hi))


def interval(value: Any, key: str, fail: Fail, *, hi: float = MAX_INTERVAL_S, zero: bool = False,
             lo: float | None = None) -> float:
    """A duration in seconds: finite, > 0 (>= 0 with `zero`), at most `hi`."""
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value > hi:
        raise fail(key, f"at most {hi:g} s, got {value!r}")
    return float(number(value, key, fail, zero=zero, lo=lo, hi=hi))


def port(value: Any, key: str, fail: Fail) -> int:
    """A TCP or UDP port number, 1..65535."""
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 65535:
        raise fail(key, f"must be a port in 1..65535, got {value!r}")
    return value


def directory(value: str, key: str, fail: Fail) -> str:
    """`value` if it names a directory, or a path not there yet whose nearest existing
    ancestor is a directory (the daemon creates the rest). Symbolic links are followed."""
    path = os.path.abspath(value)
    probe = path
    while True:
        try:
            mode = os.stat(probe).st_mode
        except (FileNotFoundError, NotADirectoryError):  # not there, or below a file: look further up
            parent = os.path.dirname(probe)
            if parent == probe:
                return path
            probe = parent
            continue
        except OSError as exc:
            raise fail(key, f"cannot use {value}: {exc.strerror}") from None
        if stat.S_ISDIR(mode):
            return path
        where = "" if probe == path else f" (its part {probe})"
        raise fail(key, f"{value}{where} is {_kind(mode)}, not a directory")


def _kind(mode: int) -> str:
    if stat.S_ISREG(mode):
        return "a regular file"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a directory"


def strings(value: Any, key: str, fail: Fail) -> list[str]:
    """`value` if it is a list of strings."""
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise fail(key, "expected a list of strings")
    return value


def endpoints(values: Any, key: str, fail: Fail) -> tuple[str, ...]:
    """Zenoh endpoints from a list of strings (`127.0.0.1:7447` means tcp), every port in
    1..65535. The endpoint's form itself is checked by `ZenohSettings`."""
    from comms.zenoh_transport import endpoints as normalise

    out = normalise(strings(values, key, fail))
    for endpoint in out:
        if endpoint.startswith("unixsock-stream/"):
            continue
        address = endpoint.split("#", 1)[0]
        text = address.rpartition(":")[2]
        if text.isdigit() and not 1 <= int(text) <= 65535:
            raise fail(key, f"port {text} of {endpoint!r} is not in 1..65535")
    return out

