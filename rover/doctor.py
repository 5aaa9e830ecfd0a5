"""`sightlink-rover doctor`: what a field engineer checks before a rover goes out, one line each.

    sightlink-rover doctor [--config /etc/sightlink/rover.toml] [--unit FILE] [--gpsd HOST:PORT]
                           [--timeout S] [--skip NAME,...]

Checks, in order (NAME for `--skip`): `config` (the file and the world load), `keys` (every
key file exists and only its owner may read it), `devices` (each device the configuration
names exists, is a character device the service's groups may open, and is allowed by the
unit file's DeviceAllow=), `addresses` (each Zenoh endpoint lies in the unit file's
IPAddressAllow=, drop-ins included), `autopilot` (heartbeat, then `--check`'s parameter
lines), `position` (the autopilot's position estimate), `gpsd` (a fix from gpsd, when
`--gpsd` names one), `camera` (frames from `sensing.camera`), `clock` (the kernel's clock is
synchronised: the order window `window_s` assumes it) and `zenoh` (a connect endpoint answers).
Each line starts with `ok`, `!!` (a failure) or `--` (not checked, and why). Exit status 0
when nothing failed, 1 otherwise, 2 for a bad command line.

Run it as an engineer, outside the service: the unit file's LoadCredential= tells where the
keys named `$CREDENTIALS_DIRECTORY/...` live, its SupplementaryGroups= which groups the daemon
has. O(number of checks) network round trips, each bounded by `--timeout`.
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import grp
import ipaddress
import json
import os
import socket
import stat
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from rover.cli import DEFAULT_PATH

UNIT_PATHS = ("/etc/systemd/system/sightlink-rover.service", "/lib/systemd/system/sightlink-rover.service",
              "/usr/lib/systemd/system/sightlink-rover.service")
CHECKS = ("config", "keys", "devices", "addresses", "autopilot", "position", "gpsd", "camera", "clock", "zenoh")


@dataclass(frozen=True)
class Line:
    """One check's outcome: `ok` True, False (a failure) or None (not checked)."""

    ok: bool | None
    name: str
    text: str

    def __str__(self) -> str:
        mark = {True: "ok", False: "!!", None: "--"}[self.ok]
        return f"  {mark}  {self.name}: {self.text}"


# ------------------------------------------------------------------ the unit file
@dataclass
class UnitFile:
    """What the doctor needs of sightlink-rover.service and its drop-ins."""

    path: Path | None
    directives: dict[str, list[str]]

    @classmethod
    def read(cls, path: str | None) -> "UnitFile":
        found = Path(path) if path else next((Path(p) for p in UNIT_PATHS if os.path.exists(p)), None)
        out: dict[str, list[str]] = {}
        if found is None or not found.is_file():
            return cls(None, out)
        drop_dir = Path("/etc/systemd/system") / (found.name + ".d")
        local_drop = found.parent / (found.name + ".d")
        drop_ins = sorted({*drop_dir.glob("*.conf"), *local_drop.glob("*.conf")}, key=lambda p: p.name)
        for file in (found, *drop_ins):
            for raw in file.read_text(errors="replace").splitlines():
                line = raw.strip()
                if not line or line.startswith(("#", ";", "[")) or "=" not in line:
                    continue
                key, _, value = line.partition("=")
                values = out.setdefault(key.strip(), [])
                if not value.strip():  # an empty assignment resets the list, as systemd reads it
                    values.clear()
                else:
                    values.append(value.strip())
        return cls(found, out)

    def credentials(self) -> dict[str, str]:
        out = {}
        for value in self.directives.get("LoadCredential", []):
            name, _, source = value.partition(":")
            out[name] = source
        return out

    def groups(self) -> set[str]:
        return {g for v in self.directives.get("SupplementaryGroups", []) for g in v.split()}

    def devices(self) -> list[str]:
        return [v.split()[0] for v in self.directives.get("DeviceAllow", [])]

    def networks(self) -> list[ipaddress.IPv4Network | ipaddress.IPv6Network] | None:
        """IPAddressAllow= as networks; None when the unit does not restrict addresses."""
        if "any" not in " ".join(self.directives.get("IPAddressDeny", [])).split():
            return None
        named = {"localhost": ["127.0.0.0/8", "::1/128"], "link-local": ["169.254.0.0/16", "fe80::/10"],
                 "multicast": ["224.0.0.0/4", "ff00::/8"], "any": ["0.0.0.0/0", "::/0"]}
        out = []
        for word in " ".join(self.directives.get("IPAddressAllow", [])).split():
            for net in named.get(word, [word]):
                out.append(ipaddress.ip_network(net, strict=False))
        return out


# ------------------------------------------------------------------ checks
def _key_paths(path: str) -> list[tuple[str, str]]:
    """(config key, file as written) of every key file the configuration names."""
    from planning.inputs import read_toml

    data = read_toml(path, what="rover configuration", max_bytes=1 << 20)
    out = []
    for table, keys in (("security", ("key_file", "fleet_key_file", "order_key_file")),
                        ("autopilot", ("signing_key_file",)), ("zenoh", ("tls_key_file",))):
        section = data.get(table, {})
        for key in keys:
            if isinstance(section, dict) and isinstance(section.get(key), str):
                out.append((f"{table}.{key}", section[key]))
    return out


def _resolve(value: str, unit: UnitFile) -> str:
    """A `$CREDENTIALS_DIRECTORY/name` path as the service would see it, from LoadCredential=."""
    if value.startswith("$CREDENTIALS_DIRECTORY/") and "CREDENTIALS_DIRECTORY" not in os.environ:
        source = unit.credentials().get(value.split("/", 1)[1])
        if source:
            return source
    return os.path.expandvars(value)


def check_keys(path: str, unit: UnitFile) -> Iterator[Line]:
    for key, value in _key_paths(path):
        file = _resolve(value, unit)
        try:
            st = os.stat(file)
        except OSError as exc:
            yield Line(False, "keys", f"{key} {file}: {exc.strerror}")
            continue
        mode = stat.S_IMODE(st.st_mode)
        if not stat.S_ISREG(st.st_mode):
            yield Line(False, "keys", f"{key} {file}: not a regular file")
        elif mode & 0o077:
            yield Line(False, "keys", f"{key} {file}: mode {mode:04o} lets group or others read it; chmod 600 {file}")
        else:
            yield Line(True, "keys", f"{key} {file}: mode {mode:04o}, owner uid {st.st_uid}")


def _credentials_dir(unit: UnitFile) -> tempfile.TemporaryDirectory | None:
    """Outside the service, a directory that links each LoadCredential= name to its source."""
    if "CREDENTIALS_DIRECTORY" in os.environ or not unit.credentials():
        return None
    tmp = tempfile.TemporaryDirectory(prefix="sightlink-doctor-")
    for name, source in unit.credentials().items():
        os.symlink(source, os.path.join(tmp.name, name))
    os.environ["CREDENTIALS_DIRECTORY"] = tmp.name
    return tmp


def check_devices(config, unit: UnitFile) -> Iterator[Line]:
    named = [("autopilot.address", config.autopilot.address)]
    if config.xbee is not None:
        named.append(("xbee.port", config.xbee.port))
    for k, source in enumerate(_cameras(config)):
        named.append((f"sensing.camera[{k}]" if len(_cameras(config)) > 1 else "sensing.camera", source))
    named = [(k, v) for k, v in named if v.startswith("/dev/")]
    if not named:
        yield Line(None, "devices", "the configuration names no device (network autopilot, no radio, no camera)")
    allowed = unit.devices()
    allowed_real = {os.path.realpath(p) for p in allowed if p.startswith("/dev/") and os.path.exists(p)}
    groups = unit.groups()
    for key, dev in named:
        try:
            st = os.stat(dev)
        except OSError as exc:
            yield Line(False, "devices", f"{key} {dev}: {exc.strerror} (plugged in? udev rules installed?)")
            continue
        if not stat.S_ISCHR(st.st_mode):
            yield Line(False, "devices", f"{key} {dev}: not a character device")
            continue
        if unit.path is not None and dev not in allowed and os.path.realpath(dev) not in allowed_real:
            yield Line(False, "devices", f"{key} {dev}: not in {unit.path.name}'s DeviceAllow= "
                                         f"({', '.join(allowed) or 'none'}): the service cannot open it")
            continue
        try:
            group = grp.getgrgid(st.st_gid).gr_name
        except KeyError:
            group = str(st.st_gid)
        mode = stat.S_IMODE(st.st_mode)
        if unit.path is not None and not (mode & 0o006 == 0o006 or (group in groups and mode & 0o060 == 0o060)):
            yield Line(False, "devices", f"{key} {dev}: group {group}, mode {mode:04o}: the service's groups "
                                         f"({', '.join(sorted(groups)) or 'none'}) may not read and write it")
            continue
        yield Line(True, "devices", f"{key} {dev}: character device, group {group}, mode {mode:04o}")


def _endpoint_host(endpoint: str) -> tuple[str, int] | None:
    body = endpoint.split("/", 1)[1] if "/" in endpoint else endpoint
    body = body.split("#")[0]
    host, _, port = body.rpartition(":")
    host = host.strip("[]")
    return (host, int(port)) if host and port.isdigit() else None


def check_addresses(config, unit: UnitFile) -> Iterator[Line]:
    if config.zenoh is None:
        yield Line(None, "addresses", "no [zenoh] table")
        return
    networks = unit.networks()
    if networks is None:
        yield Line(None, "addresses", "the unit file does not restrict addresses" if unit.path
                   else "no unit file found (--unit FILE)")
        return
    for endpoint in (*config.zenoh.connect, *config.zenoh.listen):
        where = _endpoint_host(endpoint)
        if where is None:
            yield Line(False, "addresses", f"{endpoint}: no host:port")
            continue
        try:
            addrs = {info[4][0] for info in socket.getaddrinfo(where[0], where[1], proto=socket.IPPROTO_TCP)}
        except OSError as exc:
            yield Line(False, "addresses", f"{endpoint}: cannot resolve {where[0]} ({exc})")
            continue
        outside = [a for a in sorted(addrs) if not any(ipaddress.ip_address(a.split("%")[0]) in n for n in networks)]
        if outside and ipaddress.ip_address(outside[0].split("%")[0]).is_unspecified:
            yield Line(True, "addresses", f"{endpoint}: listens on every interface; peers must come from IPAddressAllow=")
        elif outside:
            yield Line(False, "addresses", f"{endpoint}: {outside[0]} is outside IPAddressAllow= of {unit.path.name}: "
                                           f"add it in a drop-in (systemd/addresses.conf)")
        else:
            yield Line(True, "addresses", f"{endpoint}: inside IPAddressAllow=")


def check_autopilot(config, world, timeout: float) -> tuple[list[Line], object | None]:
    """Heartbeat and parameters; returns the lines and the open autopilot (None if unreachable)."""
    from rover.autopilot import AutopilotError
    from rover.check import NAMES, open_autopilot, requirements

    ap = open_autopilot(config, world)
    ap.link.heartbeats_paused = True  # the doctor must not become the autopilot's ground station
    ap.open()
    try:
        t = ap.wait_connected(timeout)
        values = ap.params.get_many(NAMES, timeout=0.5, retries=2)
    except AutopilotError as exc:
        ap.close()
        return [Line(False, "autopilot", f"{config.autopilot.address}: not reachable ({exc})")], None
    lines = [Line(True, "autopilot", f"{config.autopilot.address}: heartbeat, mode {t.mode_name}, "
                                     f"{'armed' if t.armed else 'disarmed'}")]
    lines += [Line(ok, "autopilot", text) for ok, text in requirements(config, values)]
    return lines, ap


def check_position(ap, timeout: float) -> Line:
    from rover.autopilot import AutopilotError

    try:
        t = ap.wait_position(timeout)
    except AutopilotError as exc:
        return Line(False, "position", f"no position estimate from the autopilot within {timeout:g} s ({exc})")
    return Line(True, "position", f"x {t.x:.1f} m, y {t.y:.1f} m in the world's frame")


def check_gpsd(where: str, timeout: float) -> Line:
    host, _, port = where.rpartition(":")
    deadline = time.monotonic() + timeout
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout) as sock:
            sock.sendall(b'?WATCH={"enable":true,"json":true}\n')
            buf = b""
            while time.monotonic() < deadline:
                sock.settimeout(max(0.05, deadline - time.monotonic()))
                chunk = sock.recv(4096)
                if not chunk:
                    break
                buf += chunk
                *lines, buf = buf.split(b"\n")
                for raw in lines:
                    try:
                        report = json.loads(raw)
                    except ValueError:
                        continue
                    if report.get("class") == "TPV" and report.get("mode", 0) >= 2 and "lat" in report:
                        return Line(True, "gpsd", f"{where}: {report['mode']}-D fix at "
                                                  f"{report['lat']:.6f}, {report['lon']:.6f}")
    except (OSError, ValueError) as exc:
        return Line(False, "gpsd", f"{where}: {exc}")
    return Line(False, "gpsd", f"{where}: no fix within {timeout:g} s")


def _cameras(config) -> list[str]:
    """The sources of the rover's camera rig (one or several cameras), in order."""
    rig = [m.source for m in getattr(config.sensing, "cameras", ())]
    return rig or ([config.sensing.camera] if config.sensing.camera else [])


def check_cameras(config, timeout: float) -> Iterator[Line]:
    sources = _cameras(config)
    if not sources:
        yield Line(None, "camera", "no sensing.camera: units are seen by geometry")
        return
    try:
        import cv2  # noqa: F401
    except ImportError:
        yield Line(False, "camera", "OpenCV is not installed: pip install 'sightlink[camera]'")
        return
    for source in sources:
        yield check_camera(source, timeout)


def check_camera(source: str, timeout: float) -> Line:
    import cv2
    cap = cv2.VideoCapture(int(source) if source.isdigit() else source)
    try:
        deadline = time.monotonic() + timeout
        frames, shape = 0, None
        while cap.isOpened() and frames < 3 and time.monotonic() < deadline:
            ok, frame = cap.read()
            if ok and frame is not None:
                frames, shape = frames + 1, frame.shape
            else:
                time.sleep(0.05)
    finally:
        cap.release()
    if frames < 3:
        return Line(False, "camera", f"{source}: {frames} frame(s) within {timeout:g} s")
    return Line(True, "camera", f"{source}: frames of {shape[1]}x{shape[0]}")


class _Timex(ctypes.Structure):
    _fields_ = [("modes", ctypes.c_uint), ("offset", ctypes.c_long), ("freq", ctypes.c_long),
                ("maxerror", ctypes.c_long), ("esterror", ctypes.c_long), ("status", ctypes.c_int),
                ("constant", ctypes.c_long), ("precision", ctypes.c_long), ("tolerance", ctypes.c_long),
                ("time_sec", ctypes.c_long), ("time_usec", ctypes.c_long), ("tick", ctypes.c_long),
                ("ppsfreq", ctypes.c_long), ("jitter", ctypes.c_long), ("shift", ctypes.c_int),
                ("stabil", ctypes.c_long), ("jitcnt", ctypes.c_long), ("calcnt", ctypes.c_long),
                ("errcnt", ctypes.c_long), ("stbcnt", ctypes.c_long), ("tai", ctypes.c_int),
                ("padding", ctypes.c_int * 11)]


TIME_ERROR = 5  # adjtimex(2): the clock is not synchronised


def check_clock(window_s: float) -> Line:
    """The kernel's own word (adjtimex, read only), which chrony, ntpd and timesyncd all set."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        tx = _Timex()
        state = libc.adjtimex(ctypes.byref(tx))
    except (OSError, AttributeError) as exc:
        return Line(None, "clock", f"cannot ask the kernel ({exc})")
    if state < 0:
        return Line(None, "clock", f"cannot ask the kernel (errno {ctypes.get_errno()})")
    if state == TIME_ERROR:
        return Line(False, "clock", f"not synchronised (no NTP/PPS discipline): orders older than "
                                    f"window_s = {window_s:g} s by this clock are refused; start chrony or "
                                    f"systemd-timesyncd")
    return Line(True, "clock", f"synchronised, estimated error {tx.esterror / 1000:.1f} ms")


def check_zenoh(config, timeout: float) -> Line:
    if config.zenoh is None:
        return Line(None, "zenoh", "no [zenoh] table")
    if not config.zenoh.connect:
        return Line(None, "zenoh", f"no connect endpoints (peers connect to {', '.join(config.zenoh.listen)})")
    import zenoh

    from comms.zenoh_transport import ZenohSettings

    # connect only: the daemon may be running and hold the listen endpoints
    settings = ZenohSettings(connect=config.zenoh.connect, tls=config.zenoh.tls)
    try:
        with zenoh.open(settings.config()) as session:
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                peers = list(session.info.peers_zid()) + list(session.info.routers_zid())
                if peers:
                    return Line(True, "zenoh", f"{', '.join(config.zenoh.connect)}: {len(peers)} peer(s) reached")
                time.sleep(0.05)
    except zenoh.ZError as exc:
        return Line(False, "zenoh", f"{', '.join(config.zenoh.connect)}: {exc}")
    return Line(False, "zenoh", f"{', '.join(config.zenoh.connect)}: nobody answered within {timeout:g} s")


# ------------------------------------------------------------------ the command
def run_checks(args: argparse.Namespace, emit: Callable[[Line], None]) -> int:
    """Run every check not skipped, emit each line; return how many failed."""
    from planning.errors import SightlinkError

    skip = set(args.skip)
    failed = 0

    def out(line: Line) -> None:
        nonlocal failed
        failed += line.ok is False
        emit(line)

    def skipped(name: str, why: str) -> None:
        out(Line(None, name, why))

    unit = UnitFile.read(args.unit)
    if "keys" not in skip:
        try:
            for line in check_keys(args.config, unit):
                out(line)
        except SightlinkError as exc:
            out(Line(False, "keys", str(exc)))
    creds = _credentials_dir(unit)  # after the key lines, which name the files themselves
    config = world = None
    try:
        try:
            from rover.check import world_of
            from rover.config import load_config

            config = load_config(args.config)
            world = world_of(config)
            out(Line(True, "config", f"{args.config}: vehicle {config.vehicle_id}, fleet {config.fleet}, "
                                     f"world {world.name}"))
        except SightlinkError as exc:
            out(Line(False, "config", str(exc)))
        if config is None:
            for name in CHECKS[2:]:
                if name not in skip:
                    skipped(name, "not checked: the configuration does not load")
            return failed
        for name, check in (("devices", lambda: check_devices(config, unit)),
                            ("addresses", lambda: check_addresses(config, unit))):
            if name not in skip:
                for line in check():
                    out(line)
        ap = None
        if "autopilot" not in skip or "position" not in skip:
            lines, ap = check_autopilot(config, world, args.timeout)
            for line in lines if "autopilot" not in skip else lines[:0]:
                out(line)
        try:
            if "position" not in skip:
                out(check_position(ap, args.timeout) if ap is not None
                    else Line(None, "position", "not checked: the autopilot is not reachable"))
        finally:
            if ap is not None:
                ap.close()
        if "gpsd" not in skip:
            out(check_gpsd(args.gpsd, args.timeout) if args.gpsd
                else Line(None, "gpsd", "not asked (--gpsd HOST:PORT): the rover's position comes from the autopilot"))
        if "camera" not in skip:
            for line in check_cameras(config, args.timeout):
                out(line)
        if "clock" not in skip:
            out(check_clock(config.window_s))
        if "zenoh" not in skip:
            out(check_zenoh(config, args.timeout))
    finally:
        if creds is not None:
            os.environ.pop("CREDENTIALS_DIRECTORY", None)
            creds.cleanup()
    return failed


def _names(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in CHECKS]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown check {unknown[0]!r} (one of {', '.join(CHECKS)})")
    return names


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sightlink-rover doctor", description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=DEFAULT_PATH, help=f"rover TOML configuration (default {DEFAULT_PATH})")
    parser.add_argument("--unit", metavar="FILE",
                        help="the service's unit file (default: the installed sightlink-rover.service)")
    parser.add_argument("--gpsd", metavar="HOST:PORT", help="also check a fix from this gpsd")
    parser.add_argument("--timeout", type=float, default=10.0, metavar="S",
                        help="longest wait of each network check (10)")
    parser.add_argument("--skip", type=_names, default=[], metavar="NAME,...", help=f"checks to leave out: {', '.join(CHECKS)}")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not (0 < args.timeout <= 600):
        parser.error(f"--timeout must be in (0, 600], got {args.timeout}")
    if args.gpsd and _endpoint_host(args.gpsd) is None:
        parser.error(f"--gpsd wants HOST:PORT, got {args.gpsd!r}")
    import logging

    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    failed = run_checks(args, lambda line: print(line, flush=True))
    print("doctor: all checks passed" if not failed else f"doctor: {failed} check(s) failed")
    return 0 if not failed else 1


if __name__ == "__main__":
    sys.exit(main())
