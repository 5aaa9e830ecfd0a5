"""`sightlink-rover doctor` against the simulator: a sim vehicle, gpsfake, a Zenoh peer and a
camera source rendered by `sim.camera`; then the faults a field engineer meets, one at a time.

Every line names one check; the exit status is 1 exactly when a line says `!!`.
"""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from comms.auth import Role, issue
from comms.zenoh_transport import ZenohSettings
from planning.loaders import load_world
from rover.config import config_text
from sim import nmea

from gpsfeed import gpsfake, needs_gpsfake
from helpers import free_port

REPO = Path(__file__).resolve().parents[1]
WORLD = "field"
FIELD = load_world(WORLD)
LINE = re.compile(r"^  (ok|!!|--)  ([a-z]+): (.+)$")


def _doctor(*args: str, env: dict | None = None) -> tuple[int, list[tuple[str, str, str]], str]:
    out = subprocess.run([sys.executable, "-m", "rover.cli", "doctor", *args], cwd=REPO, capture_output=True,
                         text=True, timeout=120, env=env or {**os.environ, "PYTHONPATH": str(REPO)})
    lines = [LINE.match(line).groups() for line in out.stdout.splitlines() if LINE.match(line)]
    return out.returncode, lines, out.stdout + out.stderr


@contextlib.contextmanager
def _vehicle(*params: str):
    lat, lon = FIELD.to_geo([(10.0, 10.0)])[0]
    extra = [a for p in params for a in ("--param", p)]
    proc = subprocess.Popen([sys.executable, "-m", "sim.cli", "vehicle", "--home", f"{lat:.9f},{lon:.9f},0",
                             "--listen", "tcp:127.0.0.1:0", "--sysid", "1", "--arm-delay", "0", *extra],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        yield proc.stdout.readline().split()[-1]
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@contextlib.contextmanager
def _zenoh_peer(port: int):
    import zenoh

    with zenoh.open(ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)).config()) as session:
        yield session


def _camera(tmp: Path) -> Path:
    import cv2

    from sim.camera import Pose, Renderer

    video = tmp / "camera.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (640, 480))
    renderer = Renderer(FIELD, [])
    for _ in range(8):
        writer.write(renderer.render(Pose(10.0, 10.0, 0.0)).image)
    writer.release()
    return video


#: each identity the unit file loads, and the file `issue` writes for it
CREDENTIALS = {"rover.key": "rover-1.key", "roster.json": "roster.json", "authority.pub": "authority.pub"}


def _setup(tmp: Path, address: str, zport: int, **tables) -> tuple[Path, Path]:
    keys = tmp / "etc"
    issue("demo", {1: Role.ROVER, 10: Role.UNIT, 0xFF00: Role.GROUND_STATION}, keys)
    cfg = tmp / "rover.toml"
    cfg.write_text(config_text(1, "demo", WORLD, address, connect=[f"tcp/127.0.0.1:{zport}"],
                               security={"identity_file": "$CREDENTIALS_DIRECTORY/rover.key",
                                         "roster_file": "$CREDENTIALS_DIRECTORY/roster.json",
                                         "authority_file": "$CREDENTIALS_DIRECTORY/authority.pub"},
                               tables=tables or None))
    unit = tmp / "sightlink-rover.service"
    text = (REPO / "systemd" / "sightlink-rover.service").read_text()
    for name, issued in CREDENTIALS.items():
        assert f"LoadCredential={name}:/etc/sightlink/{name}" in text
        text = text.replace(f"/etc/sightlink/{name}", str(keys / issued))
    unit.write_text(text)
    return cfg, unit


SIM_PARAMS = ("MAV_GCS_SYSID=255", "FS_GCS_ENABLE=1", "FS_ACTION=2", "FENCE_ENABLE=1", "FENCE_TYPE=6",
              "FENCE_ACTION=2")


@needs_gpsfake
@pytest.mark.slow
def test_doctor_passes_a_rover_that_is_ready(tmp_path):
    origin = FIELD.origin
    track = nmea.write_track(tmp_path / "still.nmea", origin,
                             nmea.walk([(20, 20), (25, 20)], speed=1.0, rate_hz=1.0, wait_s=120))
    zport = free_port()
    video = _camera(tmp_path)
    with _vehicle(*SIM_PARAMS) as address, _zenoh_peer(zport), gpsfake(track, cycle=0.05) as gport:
        cfg, unit = _setup(tmp_path, address, zport, sensing={"camera": str(video)},
                           roster={"vehicles": [1], "units": [10]})
        code, lines, text = _doctor("--config", str(cfg), "--unit", str(unit), "--gpsd", f"127.0.0.1:{gport}",
                                    "--timeout", "20", "--skip", "clock")
    names = {name for _, name, _ in lines}
    assert {"keys", "config", "addresses", "autopilot", "position", "gpsd", "camera", "zenoh"} <= names, text
    assert [line for line in lines if line[0] == "!!"] == [], text
    assert code == 0, text
    # the three files, then the roster checked under the authority's key
    assert sum(1 for _, name, _ in lines if name == "keys") == 4, text
    assert any(name == "keys" and t.startswith("roster ") and "signed by the authority" in t
               and "identity matches" in t for _, name, t in lines), text
    assert any(name == "camera" and "640x480" in t for _, name, t in lines), text
    assert any(name == "gpsd" and "fix" in t for _, name, t in lines), text


@pytest.mark.slow
def test_doctor_names_each_fault(tmp_path):
    zport = free_port()  # nobody listens there
    with _vehicle("MAV_GCS_SYSID=7") as address:
        cfg, unit = _setup(tmp_path, address, zport, sensing={"camera": str(tmp_path / "no-such.avi")})
        (tmp_path / "etc" / "rover-1.key").chmod(0o644)
        # a fleet on a network the unit file does not allow
        cfg.write_text(cfg.read_text().replace(f"tcp/127.0.0.1:{zport}", f"tcp/127.0.0.1:{zport}\", "
                                               f"\"tcp/203.0.113.5:{zport}"))
        code, lines, text = _doctor("--config", str(cfg), "--unit", str(unit), "--timeout", "3")
    bad = {(name, t.split(":")[0]) for mark, name, t in lines if mark == "!!"}
    assert code == 1, text
    assert ("keys", "security.identity_file " + str(tmp_path / "etc" / "rover-1.key")) in bad, text
    assert ("config", str(cfg)) in {(n, t.split(":")[0]) for m, n, t in lines if m == "!!"} or any(
        n == "config" and m == "!!" for m, n, _ in lines), text
    # the key that the config refuses leaves the rest unchecked, each line saying so
    assert all(m == "--" for m, n, _ in lines if n in ("autopilot", "zenoh", "camera")), text
    (tmp_path / "etc" / "rover-1.key").chmod(0o600)
    with _vehicle("MAV_GCS_SYSID=7") as address:
        cfg.write_text(re.sub(r'address = "tcp:[^"]+"', f'address = "{address}"', cfg.read_text()))
        code, lines, text = _doctor("--config", str(cfg), "--unit", str(unit), "--timeout", "3")
    bad = {name for mark, name, _ in lines if mark == "!!"}
    assert code == 1 and {"addresses", "autopilot", "camera", "zenoh"} <= bad, text
    assert any("203.0.113.5 is outside IPAddressAllow" in t for _, _, t in lines), text
    # the kernel's word on the clock, whichever it is here
    assert any(n == "clock" and m in ("ok", "!!") and ("synchronised" in t) for m, n, t in lines), text
    assert any(n == "autopilot" and m == "!!" and "MAV_GCS_SYSID = 7" in t for m, n, t in lines), text


def test_doctor_refuses_a_roster_the_authority_did_not_sign(tmp_path):
    cfg, unit = _setup(tmp_path, "tcp:127.0.0.1:1", free_port())
    issue("demo", {1: Role.ROVER}, tmp_path / "other")  # another authority's roster, this rover's id in it
    (tmp_path / "etc" / "roster.json").unlink()
    (tmp_path / "etc" / "roster.json").write_bytes((tmp_path / "other" / "roster.json").read_bytes())
    code, lines, text = _doctor("--config", str(cfg), "--unit", str(unit), "--skip", "clock")
    assert code == 1, text
    assert [(m, t.split(":")[0]) for m, n, t in lines if n == "keys"][:3] == \
        [("ok", f"security.{k} {tmp_path / 'etc' / f}") for k, f in
         zip(("identity_file", "roster_file", "authority_file"), CREDENTIALS.values())], text
    assert any(m == "!!" and n == "keys" and "does not verify under the authority's key" in t
               for m, n, t in lines), text


def test_doctor_refuses_a_bad_command_line():
    code, _, text = _doctor("--skip", "nonsense")
    assert code == 2 and "unknown check" in text
