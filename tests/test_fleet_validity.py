"""`sightlink-gs fleet status` shows every vehicle's validity report.

Real processes on loopback Zenoh: two vehicles running the validity protocol
(`comms.validity.ValidityService`, tests/validity_peer.py) and a publisher of forged,
misdirected and foreign-roster reports (tests/report_publisher.py); the CLI listens to them
as a user would run it.
"""

from __future__ import annotations

import json
import subprocess
import time

import pytest

from comms.auth import fleet_key, generate_key
from comms.messages import ValidityReport
from comms.protocol import Roster
from groundstation.cmd_fleet import report_json
from helpers import assert_user_error, free_ports, run_cli, start_module, stop_processes
from test_validity_service import write_views

FLEET = "fv"
ROSTER = Roster((1, 2), (10,))


# ------------------------------------------------------------------ the report as shown

def test_report_json_names_the_missing_with_a_roster_and_counts_them_without():
    roster = Roster((1, 2, 3), (10, 11))
    report = ValidityReport(2, 0x2A, roster.digest, False, roster.bitmap([3, 11]), 9, 420, 130)
    shown = report_json(report, roster, 1.23456)
    assert shown == {"vehicle_id": 2, "round_id": 42, "valid": False, "roster_digest": roster.digest,
                     "missing": 2, "missing_vehicles": [3], "missing_units": [11], "messages": 9,
                     "bytes": 420, "duration_ms": 130, "age_s": 1.235}
    bare = report_json(report, None, 0.0)
    assert (bare["missing"], bare["missing_vehicles"], bare["missing_units"]) == (2, None, None)


@pytest.mark.parametrize("args, message", [
    (["--roster-units", "10"], "at least one vehicle"),
    (["--roster-vehicles", "1,x"], "--roster-vehicles"),
    (["--roster-vehicles", "1,2", "--roster-units", "2"], "both a vehicle and a unit"),
    (["--roster-vehicles", "1,1"], "unique"),
])
def test_a_bad_roster_is_one_line_and_exit_2(args, message, tmp_path):
    key = tmp_path / "k"
    key.write_text("ab" * 32)
    key.chmod(0o600)
    out = run_cli("fleet", "status", "--once", "--fleet", FLEET, "--key-file", str(key),
                  "--connect", "tcp/127.0.0.1:1", *args)
    assert_user_error(out, message)


def test_a_bad_roster_table_is_one_line_and_exit_2(tmp_path):
    cfg = tmp_path / "gs.toml"
    cfg.write_text(f'fleet = "{FLEET}"\nkey_hex = "{"ab" * 32}"\n[roster]\nvehicles = [1, "2"]\n')
    out = run_cli("fleet", "status", "--once", "--config", str(cfg), "--connect", "tcp/127.0.0.1:1")
    assert_user_error(out, "roster.vehicles")


# ------------------------------------------------------------------ real processes

def spec(good: bytes) -> list[dict]:
    other = Roster((1, 2, 3), (10,))
    report = {"round_id": 7, "valid": False, "messages": 4, "bytes_sent": 99, "duration_ms": 50}
    return [
        # forged: sealed with a key that is not the fleet's
        {"on": 3, "sender": 3, "key": generate_key().hex(),
         "report": {**report, "initiator": 3, "roster_digest": ROSTER.digest, "missing": "00"}},
        # a vehicle speaking for another's round
        {"on": 4, "sender": 5, "key": good.hex(),
         "report": {**report, "initiator": 4, "roster_digest": ROSTER.digest, "missing": "00"}},
        # garbage and a state where a report belongs
        {"on": 7, "raw": "00112233"},
        {"on": 8, "sender": 8, "key": good.hex(), "state": True},
        # honest, on another roster (vehicles 1 and 3 missing)
        {"on": 6, "sender": 6, "key": good.hex(),
         "report": {**report, "initiator": 6, "roster_digest": other.digest, "missing": other.bitmap([1, 3]).hex()}},
    ]


def status(ports, key_file: Path, *extra: str) -> subprocess.CompletedProcess:
    connects = [a for p in ports for a in ("--connect", f"tcp/127.0.0.1:{p}")]
    return run_cli("fleet", "status", "--duration", "2.5", "--fleet", FLEET, "--key-file", str(key_file),
                   *connects, *extra)


def until(check, ports, key_file, *extra, timeout=45.0):
    """Run the CLI until `check(output)` holds; the last output."""
    end = time.monotonic() + timeout
    while True:
        out = status(ports, key_file, *extra)
        assert out.returncode == 0, out.stderr
        if check(out) or time.monotonic() > end:
            return out


@pytest.mark.slow
def test_fleet_status_shows_the_vehicles_validity_and_drops_bad_reports(tmp_path):
    master = generate_key()
    good = fleet_key(master)
    key_file = tmp_path / "master.key"
    key_file.write_text(master.hex())
    key_file.chmod(0o600)
    ports = free_ports(3)
    views = tmp_path / "views.json"
    write_views(views, {1: ([2], [10]), 2: ([1], [])})  # together they see everyone: valid
    (tmp_path / "spec.json").write_text(json.dumps(spec(good)))
    peer = ["tests.validity_peer", "--vehicles", "1,2", "--units", "10", "--key", good.hex(),
            "--fleet", FLEET, "--views", str(views), "--period", "0.5"]
    procs = [start_module(*argv) for argv in (
        peer + ["--id", "1", "--listen", f"tcp/127.0.0.1:{ports[0]}"],
        peer + ["--id", "2", "--listen", f"tcp/127.0.0.1:{ports[1]}", "--connect", f"tcp/127.0.0.1:{ports[0]}"],
        ["tests.report_publisher", "--fleet", FLEET, "--listen", f"tcp/127.0.0.1:{ports[2]}",
         "--spec", str(tmp_path / "spec.json")])]
    roster = ["--roster-vehicles", "1,2", "--roster-units", "10"]
    try:
        def shown(out) -> dict[int, dict]:
            return {r["vehicle_id"]: r for r in json.loads(out.stdout)["validity_reports"]}

        def both(valid: bool):
            return lambda out: {v: r["valid"] for v, r in shown(out).items() if v in (1, 2)} == {1: valid, 2: valid}

        # with the roster: the two vehicles' reports, valid; every bad frame dropped and counted
        out = until(both(True), ports, key_file, "--json", *roster)
        got = shown(out)
        assert set(got) == {1, 2}, got
        for v in (1, 2):
            r = got[v]
            assert (r["missing"], r["missing_vehicles"], r["missing_units"]) == (0, [], []), r
            assert r["roster_digest"] == ROSTER.digest and r["messages"] >= 2 and r["bytes"] > 0, r
            assert 0 <= r["duration_ms"] <= 1500 and 0 <= r["age_s"] < 2.5, r
        drops = json.loads(out.stdout)["drops"]
        for reason in ("report: bad signature", "report: not permitted", "report: truncated",
                       "report: unexpected message", "report: another roster"):
            assert drops.get(reason, 0) >= 1, drops

        # unit 10 walks out of sight: both report INVALID, missing unit 10
        write_views(views, {1: ([2], []), 2: ([1], [])})
        out = until(lambda o: both(False)(o) and all(shown(o)[v]["missing_units"] == [10] for v in (1, 2)),
                    ports, key_file, "--json", *roster)
        got = shown(out)
        assert {v: (r["valid"], r["missing_vehicles"], r["missing_units"]) for v, r in got.items()} == \
            {1: (False, [], [10]), 2: (False, [], [10])}, got

        # without a roster: every authenticated report, missing members counted
        out = until(lambda o: {1, 2, 6} <= set(shown(o)), ports, key_file, "--json")
        got = shown(out)
        assert set(got) == {1, 2, 6}, got
        assert (got[6]["missing"], got[6]["missing_vehicles"], got[6]["valid"]) == (2, None, False)
        assert got[1]["missing"] == 1 and "report: another roster" not in json.loads(out.stdout)["drops"]

        # the table, with the roster from --config's [roster]
        cfg = tmp_path / "gs.toml"
        cfg.write_text(f'fleet = "{FLEET}"\n[roster]\nvehicles = [1, 2]\nunits = [10]\n')
        out = until(lambda o: o.stdout.count("INVALID") >= 2, ports, key_file, "--config", str(cfg))
        lines = out.stdout.splitlines()
        assert "validity: 2 vehicle(s) reporting (roster of 2 vehicle(s), 1 unit(s))" in lines, out.stdout
        rows = {int(line.split()[0]): line.split() for line in lines if line.split()[1:2] == ["INVALID"]}
        assert set(rows) == {1, 2} and all(r[3:5] == ["units", "10"] for r in rows.values()), out.stdout
        assert any(line.startswith("dropped: ") and "report: bad signature" in line for line in lines), out.stdout
    finally:
        for err in stop_processes(procs):
            assert "Traceback" not in err, err
