"""Install profiles: what a rover installs, what its daemons import, what a Pi can install.

- every runtime dependency of the rover profile (`pip install 'sightlink[camera]'`, followed
  through the installed dependency tree with the markers of CPython 3.11 on aarch64 Linux)
  has an aarch64 wheel for CPython 3.11 (or abi3), or is a pure-Python source, in the list
  the project keeps (scripts/aarch64-wheels.txt, written by scripts/aarch64_wheels.py; no
  network here), at a version the requirement allows;
- the rover and unit daemons start without the ground station's and the simulator's modules;
- `sightlink-rover --help` loads neither the daemon nor numpy, and names every subcommand;
- a command that needs an extra this installation lacks says which, in one line, exit 2.
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.markers import Marker
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name, parse_wheel_filename
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
LIST = ROOT / "scripts" / "aarch64-wheels.txt"
PI = {"python_version": "3.11", "python_full_version": "3.11.2", "platform_machine": "aarch64",
      "sys_platform": "linux", "platform_system": "Linux", "os_name": "posix",
      "implementation_name": "cpython", "platform_python_implementation": "CPython", "extra": ""}
#: Raspberry Pi OS Bookworm's glibc
PI_GLIBC = (2, 36)
#: never imported by a rover or unit daemon at start
NOT_ON_A_ROVER = ["numba", "llvmlite", "matplotlib", "simpy", "mcap", "networkx", "yaml", "cv2"]


def _project() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def _listed() -> dict[str, tuple[Version, str]]:
    out = {}
    for line in LIST.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, version, how = line.split()
            out[canonicalize_name(name)] = (Version(version), how)
    return out


def _runtime_tree() -> dict[str, list[Requirement]]:
    """Every distribution the rover profile pulls in -> the requirements that name it."""
    project = _project()
    todo = [Requirement(r) for r in project["dependencies"] + project["optional-dependencies"]["camera"]]
    seen: dict[str, list[Requirement]] = {}
    while todo:
        req = todo.pop()
        if req.marker is not None and not req.marker.evaluate(PI):
            continue
        name = canonicalize_name(req.name)
        first = name not in seen
        seen.setdefault(name, []).append(req)
        if first:
            for sub in metadata.requires(req.name) or []:
                sub_req = Requirement(sub)
                # an extra of the dependency is not asked for: its requirements stay out
                if sub_req.marker is None or Marker(str(sub_req.marker)).evaluate(PI):
                    todo.append(sub_req)
    return seen


def _pi_installable(how: str) -> bool:
    if how.startswith("pure-python-sdist:"):
        return True
    _, _, _, tags = parse_wheel_filename(how)
    for tag in tags:
        py_ok = tag.interpreter in ("py3", "py2.py3", "cp311") or (
            tag.abi == "abi3" and tag.interpreter.startswith("cp3") and int(tag.interpreter[3:]) <= 11)
        if tag.platform == "any":
            plat_ok = True
        elif tag.platform.endswith("_aarch64"):
            if tag.platform.startswith("manylinux2014"):
                plat_ok = True
            else:
                major, minor = tag.platform.split("_")[1:3]
                plat_ok = (int(major), int(minor)) <= PI_GLIBC
        else:
            plat_ok = False
        if py_ok and plat_ok:
            return True
    return False


def test_every_rover_dependency_installs_on_a_pi():
    listed = _listed()
    tree = _runtime_tree()
    assert {"numpy", "pymavlink", "eclipse-zenoh", "lxml", "opencv-python-headless"} <= set(tree)
    for name, reqs in sorted(tree.items()):
        assert name in listed, f"{name} is a rover dependency but not in {LIST.name}: run scripts/aarch64_wheels.py"
        version, how = listed[name]
        assert _pi_installable(how), f"{name}: {how} does not install on aarch64 CPython 3.11"
        for req in reqs:
            assert req.specifier.contains(version, prereleases=True), f"{name} {version} does not meet {req}"


def test_the_checker_refuses_what_a_pi_cannot_install():
    assert not _pi_installable("numpy-2.4.6-cp311-cp311-manylinux_2_28_x86_64.whl")
    assert not _pi_installable("numpy-2.4.6-cp312-cp312-manylinux_2_28_aarch64.whl")
    assert not _pi_installable("foo-1.0-cp311-cp311-manylinux_2_39_aarch64.whl")  # newer glibc than Bookworm's
    assert _pi_installable("foo-1.0-cp39-abi3-manylinux_2_28_aarch64.whl")


def test_the_base_install_holds_no_ground_station_or_simulator_package():
    base = {canonicalize_name(Requirement(r).name) for r in _project()["dependencies"]}
    assert not base & {"numba", "matplotlib", "simpy", "mcap", "networkx", "pyyaml", "opencv-python-headless"}
    extras = _project()["optional-dependencies"]
    assert "sightlink[sim]" in extras["test"] and "sightlink[gs,camera]" in extras["sim"]


def _loaded_after(code: str) -> list[str]:
    probe = f"{code}\nimport sys\nprint(' '.join(sorted(m for m in {NOT_ON_A_ROVER!r} if m in sys.modules)))"
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=True)
    return out.stdout.split()


def test_the_daemons_start_without_the_extras():
    assert _loaded_after("import rover.daemon, rover.network, rover.recovery, unit.daemon") == []


def test_the_checks_do_not_import_the_daemon():
    # rover.check opens the autopilot for the daemon, --check and doctor: no circle with the daemon
    code = "import sys, rover.check, rover.doctor\nprint('rover.daemon' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_rover_help_is_light_and_complete():
    code = ("import contextlib, io, sys\nfrom rover.cli import main\nout = io.StringIO()\n"
            "with contextlib.redirect_stdout(out):\n    try: main(['--help'])\n    except SystemExit: pass\n"
            "heavy = [m for m in ('rover.daemon', 'numpy', 'comms.auth', 'zenoh', 'pymavlink') if m in sys.modules]\n"
            "print(heavy)\nprint(out.getvalue())")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    heavy, _, text = out.partition("\n")
    assert heavy == "[]"
    for word in ("--config", "--check", "doctor", "detect"):
        assert word in text


@pytest.mark.parametrize("blocked, argv, extra", [
    ("networkx", ["place", "urban", "--unit", "10,10", "--vehicles", "2"], "gs"),
    ("cv2", ["detect", "x.png"], "camera"),
])
def test_a_missing_extra_is_one_line(blocked, argv, extra):
    # the only way to lack an installed module here is to hide it from this process
    main = "rover.cli" if argv[0] == "detect" else "groundstation.cli"
    code = f"import sys\nsys.modules[{blocked!r}] = None\nfrom {main} import main\nsys.exit(main({argv!r}))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 2, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and f"sightlink[{extra}]" in out.stderr
    assert "Traceback" not in out.stderr


def test_a_camera_without_opencv_is_a_configuration_error(tmp_path):
    from rover.config import config_text

    key = tmp_path / "master.key"
    key.write_text("ab" * 32)
    key.chmod(0o600)
    cfg = tmp_path / "rover.toml"
    cfg.write_text(config_text(1, "demo", "field", "tcp:127.0.0.1:5760", key_file=str(key),
                               listen=["tcp/127.0.0.1:7447"], tables={"roster": {"vehicles": [1], "units": [10]},
                                                                      "sensing": {"camera": "/dev/video0"}}))
    code = f"import sys\nsys.modules['cv2'] = None\nfrom rover.cli import main\nsys.exit(main(['--config', {str(cfg)!r}]))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "sensing.camera" in out.stderr and "sightlink[camera]" in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
