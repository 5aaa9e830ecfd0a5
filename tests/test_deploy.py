"""Deployment as on a Raspberry Pi: unit files, udev names, the address allow-list.

- every unit file verifies cleanly (`systemd-analyze verify`, any stderr a failure), alone
  and with the address drop-in, and rates at most 1.5 in `systemd-analyze security`;
- every stable name the udev rules give (/dev/sightlink/...) is allowed by the unit files
  of the daemons that open it, and the example configurations use those names;
- the default allow-list takes carrier-grade NAT/VPN addresses (100.64.0.0/10), and the
  drop-in replaces the list rather than adding to it.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import unitfiles

SYSTEMD = Path(__file__).resolve().parents[1] / "systemd"
UNITS = {"rover": SYSTEMD / "sightlink-rover.service", "unit": SYSTEMD / "sightlink-unit.service",
         "gs": SYSTEMD / "sightlink-gs.service"}
RULES = SYSTEMD / "99-sightlink.rules"
DROP_IN = SYSTEMD / "addresses.conf"
#: which daemon opens which named device
OPENS = {"rover": {"autopilot", "xbee", "camera"}, "unit": {"xbee"}, "gs": {"xbee"}}
needs_analyze = pytest.mark.skipif(not unitfiles.HAVE_ANALYZE, reason="systemd-analyze not installed")


def _rule_names() -> dict[str, set[str]]:
    """name under /dev/sightlink -> the groups the rules give it; checks each rule's syntax."""
    names: dict[str, set[str]] = {}
    pair = re.compile(r'^([A-Z_]+(?:\{[^}]+\})?)(==|!=|\+=|-=|:=|=)"([^"]*)"$')
    for line in RULES.read_text().splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        fields: dict[str, tuple[str, str]] = {}
        for item in (part.strip() for part in line.split(", ")):
            m = pair.match(item)
            assert m, f"not a udev key/value: {item!r} in {line!r}"
            fields[m.group(1)] = (m.group(2), m.group(3))
        op, link = fields["SYMLINK"]
        assert op == "+=" and link.startswith("sightlink/")
        assert fields["MODE"] == ("=", "0660")
        names.setdefault(link.split("/", 1)[1], set()).add(fields["GROUP"][1])
    return names


def test_udev_names_are_what_the_unit_files_allow():
    names = _rule_names()
    assert set(names) == {"autopilot", "xbee", "camera"}
    for daemon, unit in UNITS.items():
        allowed = {v.split()[0] for v in unitfiles.directives(unit)["DeviceAllow"]}
        assert unitfiles.directives(unit)["DevicePolicy"] == ["closed"]
        for name in OPENS[daemon]:
            assert f"/dev/sightlink/{name}" in allowed, (daemon, name)
        groups = set(unitfiles.directives(unit).get("SupplementaryGroups", [""])[0].split())
        for name in OPENS[daemon]:
            assert names[name] & groups, f"{daemon} is in no group that may open /dev/sightlink/{name}"


def test_example_configurations_name_the_stable_devices():
    rover = (SYSTEMD / "rover.example.toml").read_text()
    assert "/dev/sightlink/autopilot" in rover and "/dev/sightlink/xbee" in rover and "/dev/sightlink/camera" in rover
    assert "/dev/sightlink/xbee" in (SYSTEMD / "unit.example.toml").read_text()


def test_default_allow_list_takes_vpn_addresses_and_the_drop_in_replaces_it():
    for unit in UNITS.values():
        d = unitfiles.directives(unit)
        assert d["IPAddressDeny"] == ["any"]
        allowed = " ".join(d["IPAddressAllow"]).split()
        assert {"localhost", "100.64.0.0/10", "10.0.0.0/8", "192.168.0.0/16"} <= set(allowed)
    drop = unitfiles.directives(DROP_IN)["IPAddressAllow"]
    assert drop[0] == "" and "localhost" in drop[1]


def _with_drop_in(unit: Path, tmp: Path, script: str) -> Path:
    copy = unitfiles.for_this_machine(unit, tmp, script)
    extra = "\n".join(line for line in DROP_IN.read_text().splitlines() if line and not line.startswith("["))
    copy.write_text(copy.read_text().replace("\n[Install]", "\n" + extra + "\n\n[Install]"))
    return copy


@needs_analyze
@pytest.mark.parametrize("daemon", sorted(UNITS))
def test_unit_files_verify_and_rate_at_most_1_5(daemon, tmp_path):
    script = f"sightlink-{daemon}"
    unit = unitfiles.for_this_machine(UNITS[daemon], tmp_path, script)
    assert unitfiles.verify_errors(unit) == ""
    assert unitfiles.exposure(unit) <= 1.5
    (tmp_path / "d").mkdir()
    with_drop_in = _with_drop_in(UNITS[daemon], tmp_path / "d", script)
    assert unitfiles.verify_errors(with_drop_in) == ""
    assert unitfiles.exposure(with_drop_in) <= 1.5
