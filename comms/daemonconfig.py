"""What every fleet daemon's configuration and command line are made of, kept once.

The rover, the unit and the ground-station service each read one TOML file and report the
first problem as one line naming the file and the key ("<file>: <section>.<key>: ..."),
which the command line prints before exiting with status 2. The checks are the same in
every daemon, so they live here and a daemon adds only its own table of keys
(`Schema`: section -> key -> type) and the checks that belong to its meaning:

- `check_schema`: unknown sections and keys are refused (a typo must not fall back to a
  default silently), every value has its type (a bool is no number);
- `number`, `rate`, `interval`: finite, positive (or non-negative where zero means
  something) and within bounds that make sense for what they count; rates are at least
  `MIN_RATE_HZ` (one message in 100 s: below that a rate is a typo, and 1e-300 Hz would
  make a daemon wait 1e300 s for its next message without a word), intervals at most
  `MAX_INTERVAL_S` unless the caller says otherwise;
- `port`, `endpoints`: ports in 1..65535, in Zenoh's `host:port` endpoints too;
- `directory`: a directory the daemon will write to is one, or does not exist yet below one
  (never a regular file, a FIFO or a device);
- `member_id`, `fleet_name`, `world_name`, `zenoh_settings`, `xbee_config`: the values and
  transport tables every member has;
- `daemon_parser`, `log_to_stderr`, `run_cli`: the command line's `--config`, `-v`,
  `--check`, logging to stderr, and a `SightlinkError` turned into one line and exit 2.
- `toml_value`, `toml_text`: a configuration written back as TOML (each daemon's
  `config_text`, for the simulator and the tests that start daemons).

Every check takes the caller's `fail(key, message)`, which builds the exception, so the
words and the file name come out alike whoever asks. O(1) per value, O(keys) per table.

A new daemon, in full::

    SCHEMA = {"": {"fleet": str, "world": str, "rate_hz": (int, float)},
              "zenoh": {"mode": str, "listen": list, "connect": list}}

    def parse(data: dict, source: str, base: Path | None) -> Settings:
        def fail(key, message):
            return SightlinkError(f"{source}: {key}: {message}")
        check_schema(data, SCHEMA, fail, own=("xbee",))
        return Settings(fleet_name(data["fleet"], fail), world_name(data["world"], base),
                        rate(data.get("rate_hz", 1.0), "rate_hz", fail, hi=10),
                        zenoh_settings(data.get("zenoh", {}), fail))

    def cli(argv=None) -> int:
        args = daemon_parser("sightlink-x", "what it does", "/etc/sightlink/x.toml", "x").parse_args(argv)
        log_to_stderr(args.verbose)
        return run_cli("sightlink-x", lambda: main(load(args.config)))

(with `load` reading the file through `planning.inputs.read_toml`).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import stat
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from planning.errors import SightlinkError
from planning.inputs import file_kind

#: builds the exception for a bad key: fail(key, message)
Fail = Callable[[str, str], Exception]
#: a daemon's keys: section ("" for the top level) -> key -> accepted type(s)
Schema = Mapping[str, Mapping[str, type | tuple[type, ...]]]
#: highest member id; ids from 0xFF00 are ground stations
MAX_MEMBER_ID = 0xFEFF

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
        raise fail(key, f"{value}{where} is {file_kind(mode)}, not a directory")


def config_path(value: str, key: str, base: Path | None, fail: Callable[[str, str], Exception]) -> Path:
    """A path named in a configuration file: environment variables expanded (e.g.
    "$CREDENTIALS_DIRECTORY/rover.key" under systemd's LoadCredential), relative to `base`."""
    expanded = os.path.expandvars(value)
    if "$" in expanded:
        raise fail(key, f"{value!r} names an unset environment variable")
    p = Path(expanded)
    return p if p.is_absolute() or base is None else base / p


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



# --------------------------------------------------------------------------- tables and types
def check_table(table: dict, schema: Mapping[str, type | tuple[type, ...]], prefix: str, fail: Fail) -> None:
    """Every key of `table` is in `schema` and of its type (a bool is no int or float)."""
    for key, value in table.items():
        if key not in schema:
            raise fail(prefix + key, f"unknown key (known: {', '.join(schema)})")
        expected = schema[key] if isinstance(schema[key], tuple) else (schema[key],)
        ok = isinstance(value, expected) and not (isinstance(value, bool) and bool not in expected)
        if not ok:
            names = " or ".join(t.__name__ for t in expected)
            raise fail(prefix + key, f"expected {names.replace('str', 'a string').replace('list', 'a list')}, "
                                     f"got {value!r}")


def check_schema(data: dict, schema: Schema, fail: Fail, own: tuple[str, ...] = ()) -> None:
    """Every section and key of a parsed document is in `schema`, of its type; the sections
    in `own` are checked by their own loader (`xbee_config`)."""
    for key, value in data.items():
        if isinstance(value, dict):
            if key in own:
                continue
            if key not in schema or key == "":
                known = [s for s in schema if s] + list(own)
                raise fail(f"[{key}]", f"unknown section (known: {', '.join(known)})")
            check_table(value, schema[key], f"{key}.", fail)
        else:
            check_table({key: value}, schema[""], "", fail)


def member_id(value: int, key: str, fail: Fail) -> int:
    """A vehicle's or unit's id, 1..MAX_MEMBER_ID."""
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_MEMBER_ID:
        raise fail(key, f"must be in 1..{MAX_MEMBER_ID} (ids from 0xFF00 are ground stations), got {value!r}")
    return value


def fleet_name(value: str, fail: Fail, key: str = "fleet") -> str:
    """A fleet name that can be a chunk of every key expression (`comms.transport.FleetKeys`)."""
    from comms.transport import FleetKeys

    try:
        FleetKeys(value)
    except SightlinkError as exc:
        raise fail(key, str(exc)) from None
    return value


def world_name(value: str, base: Path | None) -> str:
    """A world as the daemon loads it: a name of a bundled world stays as it is, a path is
    made absolute against the configuration file's folder `base`."""
    if ("/" in value or value.endswith((".geojson", ".json", ".yaml"))) and base is not None \
            and not os.path.isabs(value):
        return str((base / value).resolve())
    return value


def zenoh_settings(table: dict, fail: Fail, tls: Any = None):
    """`comms.zenoh_transport.ZenohSettings` from a [zenoh] table (mode, listen, connect)."""
    from comms.zenoh_transport import ZenohSettings

    listen = endpoints(table.get("listen", []), "zenoh.listen", fail)
    connect = endpoints(table.get("connect", []), "zenoh.connect", fail)
    try:
        return ZenohSettings(listen=listen, connect=connect, mode=table.get("mode", "peer"), tls=tls)
    except SightlinkError as exc:
        raise fail("zenoh", str(exc)) from None


def xbee_config(table: dict, source: str):
    """`comms.xbee_transport.XBeeConfig` from an [xbee] table; it checks its own keys."""
    from comms.xbee_transport import XBeeConfig

    return XBeeConfig.from_table(table, source)


# --------------------------------------------------------------------------- writing one
def toml_value(v: Any) -> str:
    """One TOML value: booleans, strings (a JSON string is a valid TOML basic string), lists, numbers."""
    import json

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return repr(v)


def toml_text(top: dict[str, Any], tables: dict[str, dict[str, Any] | None]) -> str:
    """A TOML document: the `top` keys, then one [table] per non-empty entry (None values left out)."""
    lines = [f"{k} = {toml_value(v)}" for k, v in top.items() if v is not None]
    for name, table in tables.items():
        if table is not None:
            lines += ["", f"[{name}]", *(f"{k} = {toml_value(v)}" for k, v in table.items() if v is not None)]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- the command line
def daemon_parser(prog: str, description: str, default_path: str, what: str,
                  check_help: str = "validate the configuration and the world, then exit") -> argparse.ArgumentParser:
    """The arguments every daemon takes: --config, -v/--verbose, --check."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--config", default=default_path, help=f"{what} TOML configuration (default {default_path})")
    parser.add_argument("-v", "--verbose", action="store_true", help="log details")
    parser.add_argument("--check", action="store_true", help=check_help)
    return parser


def log_to_stderr(verbose: bool) -> None:
    """The daemons' logging: one line per record on stderr; under systemd journald adds the time
    (it sets JOURNAL_STREAM), elsewhere (a mission's log files, a terminal) the line carries it."""
    stamp = "" if os.environ.get("JOURNAL_STREAM") else "%(asctime)s "
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr,
                        format=stamp + "%(levelname)s %(name)s: %(message)s")


def run_cli(prog: str, body: Callable[[], int]) -> int:
    """`body()`'s exit status; a `SightlinkError` is one line on stderr and exit status 2."""
    try:
        return body()
    except SightlinkError as exc:
        print(f"{prog}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
