"""A corpus of bad inputs fed to every subcommand: one line on stderr, exit 2, fast, bounded.

Each case names a class of trouble (traceback, memory bomb, hang, huge count, bad value
accepted silently, absurd endpoint). Most run in this process through `main(argv)`; those
that could exhaust memory, hang on a FIFO, or need a real signal run as subprocesses with an
address-space limit of 1 GB and a 10 s timeout.
"""

from __future__ import annotations

import io
import json
import os
import resource
import signal
import subprocess
import sys

import numpy as np
import pytest

from helpers import assert_user_error, run_main

GS, SIM, ROVER = "groundstation.cli", "sim.cli", "rover.daemon"
LIMIT_AS = 1 << 30
TIMEOUT = 10.0

SQUARE = [[[0, 0], [100, 0], [100, 100], [0, 100], [0, 0]]]


def fc(boundary=SQUARE, obstacles=(), props=None, fprops=None) -> dict:
    feats = [{"type": "Feature", "properties": fprops if fprops is not None else {"role": "boundary"},
              "geometry": {"type": "Polygon", "coordinates": boundary}}]
    feats += [{"type": "Feature", "properties": {"role": "obstacle"}, "geometry": {"type": "Polygon", "coordinates": o}}
              for o in obstacles]
    out = {"type": "FeatureCollection", "features": feats}
    if props is not None:
        out["properties"] = props
    return out


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    """Bad files of every kind, by name."""
    d = tmp_path_factory.mktemp("corpus")
    f: dict[str, str] = {}

    def put(name: str, data: bytes | str) -> str:
        p = d / name
        p.write_bytes(data.encode() if isinstance(data, str) else data)
        f[name] = str(p)
        return str(p)

    # worlds
    put("ring_flat.geojson", json.dumps(fc([[1, 2, 3, 4]])))
    put("digits.geojson", json.dumps(fc()).replace("100", "1" * 401, 1))
    put("props_list.geojson", json.dumps(fc(fprops=["role", "boundary"])))
    put("coll_props_list.geojson", json.dumps(fc(props=[1, 2])))
    put("deep.geojson", "[" * 100_000 + "]" * 100_000)
    put("huge_square.geojson", json.dumps(fc([[[0, 0], [1e308, 0], [1e308, 1e308], [0, 1e308], [0, 0]]])))
    put("nan.geojson", json.dumps(fc()).replace("100", "NaN", 1))
    put("binary.geojson", bytes(range(256)) * 8)
    put("latin1.geojson", json.dumps(fc()).replace('"boundary"', '"b\u00e9"').encode("latin-1"))
    put("truncated.geojson", json.dumps(fc())[:40])
    put("empty.geojson", "")
    put("point.geojson", json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"role": "boundary"}, "geometry": {"type": "Point", "coordinates": [1, 2]}}]}))
    put("origin_bad.geojson", json.dumps(fc(props={"origin": {"lat": "x", "lon": 2}})))
    n = 250_000  # more vertices than the default limit
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.column_stack([50 + 40 * np.cos(ang), 50 + 40 * np.sin(ang)]).round(6).tolist()
    put("many_vertices.geojson", json.dumps(fc([ring + [ring[0]]])))
    (d / "zero.geojson").symlink_to("/dev/zero")
    f["zero.geojson"] = str(d / "zero.geojson")
    os.mkfifo(d / "fifo.geojson")
    f["fifo.geojson"] = str(d / "fifo.geojson")
    (d / "dir.geojson").mkdir()
    f["dir.geojson"] = str(d / "dir.geojson")

    # map_server maps
    import cv2

    cv2.imwrite(str(d / "ok.pgm"), np.full((20, 20), 254, np.uint8))
    base = "image: ok.pgm\nresolution: 0.5\norigin: [0, 0, 0]\n"
    put("negate_str.yaml", base + "negate: 'yes'\n")
    put("negate_list.yaml", base + "negate: [1]\n")
    put("res_huge.yaml", "image: ok.pgm\nresolution: 1e300\norigin: [0, 0, 0]\n")
    put("res_neg.yaml", "image: ok.pgm\nresolution: -1\norigin: [0, 0, 0]\n")
    put("res_nan.yaml", "image: ok.pgm\nresolution: .nan\norigin: [0, 0, 0]\n")
    put("mode_bad.yaml", base + "mode: [trinary]\n")
    bomb = "a: &a [" + ",".join(["x"] * 9) + "]\n" + "".join(
        f"{chr(98 + i)}: &{chr(98 + i)} [" + ",".join([f"*{chr(97 + i)}"] * 9) + "]\n" for i in range(9))
    put("alias_bomb.yaml", bomb + "image: *j\nresolution: 0.5\norigin: [0, 0, 0]\n")
    put("list.yaml", "- 1\n- 2\n")
    put("missing_image.yaml", "image: nope.pgm\nresolution: 0.5\norigin: [0, 0, 0]\n")
    (d / "zero.pgm").symlink_to("/dev/zero")
    put("zero_image.yaml", "image: zero.pgm\nresolution: 0.5\norigin: [0, 0, 0]\n")
    os.mkfifo(d / "fifo.pgm")
    put("fifo_image.yaml", "image: fifo.pgm\nresolution: 0.5\norigin: [0, 0, 0]\n")
    # a PNG whose header claims 20000 × 20000 cells
    ok, png = cv2.imencode(".png", np.zeros((4, 4), np.uint8))
    png = bytearray(png.tobytes())
    png[16:24] = (20000).to_bytes(4, "big") * 2
    put("big.png", bytes(png))
    put("big_image.yaml", "image: big.png\nresolution: 0.5\norigin: [0, 0, 0]\n")

    # state files
    put("state_deep.json", '{"vehicles": ' + "[" * 50_000 + "]" * 50_000 + "}")
    put("state_nan.json", '{"vehicles": [{"x": NaN, "y": 1}]}')
    put("state_str.json", '{"vehicles": [{"x": "1", "y": 1}]}')
    put("state_dict.json", '{"vehicles": {"x": 1}}')
    put("state_big.json", '{"vehicles": [{"x": 1e400, "y": 1}]}')
    put("state_list.json", "[1, 2]")
    put("state_binary.json", b"\xff\xfe\x00\x01" * 100)
    put("state_units.json", json.dumps({"units": [{"x": 5 + (i % 30) * 4, "y": 5 + (i // 30) * 3}
                                                   for i in range(900)]}))
    (d / "state_zero.json").symlink_to("/dev/zero")
    f["state_zero.json"] = str(d / "state_zero.json")
    os.mkfifo(d / "state_fifo.json")
    f["state_fifo.json"] = str(d / "state_fifo.json")

    # saved communication maps
    put("map_garbage.npz", b"PK\x03\x04" + os.urandom(200))
    put("map_text.npz", "not a map")
    _zip_bomb(d / "map_bomb.npz", _npy_zeros(50_000_000), copies=60)  # 3 GB inflated, ~3 MB on disk
    f["map_bomb.npz"] = str(d / "map_bomb.npz")
    np.savez(d / "map_pickle.npz", meta=np.array([{"a": 1}], dtype=object))
    f["map_pickle.npz"] = str(d / "map_pickle.npz")
    put("map_empty.npz", "")
    (d / "map_zero.npz").symlink_to("/dev/zero")
    f["map_zero.npz"] = str(d / "map_zero.npz")

    # keys and configurations
    put("key_binary", bytes(range(256)))
    put("key_latin1", "caf\xe9".encode("latin-1"))
    put("key_short", "abcd\n")
    put("key_empty", "")
    (d / "key_zero").symlink_to("/dev/zero")
    f["key_zero"] = str(d / "key_zero")
    os.mkfifo(d / "key_fifo")
    f["key_fifo"] = str(d / "key_fifo")
    key = put("key_good", "00" * 32 + "\n")
    os.chmod(key, 0o600)
    put("gs_binary.toml", bytes(range(256)))
    put("gs_connect5.toml", 'fleet = "f"\nkey_hex = "' + "00" * 32 + '"\n[zenoh]\nconnect = [5]\n')
    put("gs_port.toml", 'fleet = "f"\nkey_hex = "' + "00" * 32 + '"\n[zenoh]\nconnect = ["tcp/127.0.0.1:99999"]\n')
    put("gs_host.toml", 'fleet = "f"\nkey_hex = "' + "00" * 32 + '"\n[zenoh]\nconnect = ["tcp/999.1.1.1:7447"]\n')
    put("gs_mode.toml", 'fleet = "f"\nkey_hex = "' + "00" * 32 + '"\n[zenoh]\nmode = 5\n')
    put("gs_deep.toml", "a = " + "[" * 5000 + "]" * 5000 + "\n")
    put("gs_nan.toml", 'fleet = "f"\nsender = nan\n')
    put("gs_fleet_int.toml", 'fleet = 5\nkey_hex = "' + "00" * 32 + '"\n')
    put("gs_clock_origin.toml", 'fleet = "f"\nkey_hex = "' + "00" * 32 + '"\n[clock]\nspeedup = 4\n')
    put("gs_clock_zero.toml", 'fleet = "f"\nkey_hex = "' + "00" * 32 + '"\n[clock]\nspeedup = 0\norigin_unix = 1\n')
    (d / "gs_zero.toml").symlink_to("/dev/zero")
    f["gs_zero.toml"] = str(d / "gs_zero.toml")
    os.mkfifo(d / "gs_fifo.toml")
    f["gs_fifo.toml"] = str(d / "gs_fifo.toml")
    f["dir"] = str(d)
    return f


def _zip_bomb(path, member: bytes, copies: int) -> None:
    """A zip of `copies` deflated copies of `member`, compressed once (as a real bomb is made)."""
    import struct
    import zlib

    comp = zlib.compressobj(9, zlib.DEFLATED, -15)
    raw = comp.compress(member) + comp.flush()
    crc = zlib.crc32(member)
    out, central = io.BytesIO(), io.BytesIO()
    for k in range(copies):
        name = f"m{k}.npy".encode()
        offset = out.tell()
        out.write(struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, 0, crc, len(raw), len(member), len(name), 0))
        out.write(name + raw)
        central.write(struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 8, 0, 0, crc, len(raw), len(member),
                                  len(name), 0, 0, 0, 0, 0, offset) + name)
    start = out.tell()
    out.write(central.getvalue())
    out.write(struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, copies, copies, len(central.getvalue()), start, 0))
    path.write_bytes(out.getvalue())


def _npy_zeros(nbytes: int) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": (nbytes // 8,)})
    return buf.getvalue() + bytes(nbytes - nbytes % 8)


OK = "urban"
UNIT, OP = "150,100", "10,10"

#: (program, argv with {file} placeholders, what the message must mention), run in-process
IN_PROCESS = [
    # worlds, every command that takes one
    *[(GS, [cmd, "{%s}" % w, *extra], needle)
      for cmd, extra in [("visibility", ["--at", "5,5"]),
                         ("relay-map", ["--operator", "5,5", "--relays", "1", "--save", "{dir}/m.npz"]),
                         ("relay-chain", ["--operator", "5,5", "--unit", "9,9", "--relays", "1"]),
                         ("relay-tree", ["--operator", "5,5", "--unit", "9,9", "--relays", "1"]),
                         ("check", ["--vehicle", "5,5"]), ("recover", ["--vehicle", "5,5"]),
                         ("place", ["--unit", "5,5", "--vehicles", "1"]),
                         ("plan-path", ["--start", "5,5,0", "--goal", "9,9", "--iterations", "10"])]
      for w, needle in [("ring_flat.geojson", "position"), ("digits.geojson", "digits"),
                        ("props_list.geojson", "properties"), ("coll_props_list.geojson", "properties"),
                        ("deep.geojson", "nested"), ("huge_square.geojson", "within"), ("nan.geojson", "non-finite"),
                        ("binary.geojson", "binary"), ("latin1.geojson", "UTF-8"), ("truncated.geojson", "JSON"),
                        ("empty.geojson", "JSON"), ("point.geojson", "Point"), ("origin_bad.geojson", "origin"),
                        ("dir.geojson", "directory"), ("negate_str.yaml", "negate"),
                        ("negate_list.yaml", "negate"), ("res_huge.yaml", "resolution"),
                        ("res_neg.yaml", "resolution"), ("res_nan.yaml", "non-finite"), ("mode_bad.yaml", "mode"),
                        ("list.yaml", "mapping"), ("missing_image.yaml", "no such file"),
                        ("big_image.yaml", "--max-cells")]],
    # numbers and counts
    (GS, ["visibility", OK, "--at", "1e400,5"], "finite"),
    (GS, ["visibility", OK, "--at", "5"], "X,Y"),
    (GS, ["visibility", OK, "--at", "10,10", "--range", "nan"], "finite"),
    (GS, ["relay-map", OK, "--operator", OP, "--relays", "1000000000", "--save", "{dir}/m.npz"], "--relays"),
    (GS, ["relay-map", OK, "--operator", OP, "--relays", "-1", "--save", "{dir}/m.npz"], "--relays"),
    (GS, ["relay-map", OK, "--operator", OP, "--relays", "1" * 401, "--save", "{dir}/m.npz"], "--relays"),
    (GS, ["relay-map", OK, "--operator", OP, "--relays", "2", "--grid", "0.01", "--force", "--save",
          "{dir}/m.npz"], "--max-memory"),
    (GS, ["relay-map", OK, "--operator", OP, "--relays", "2", "--grid", "1e300", "--save", "{dir}/m.npz"], "grid"),
    (GS, ["relay-map", OK, "--operator", OP, "--relays", "2", "--grid", "nan", "--save", "{dir}/m.npz"], "finite"),
    # a step that overflows any count, refused from the estimate (no tiling, no traceback)
    (GS, ["relay-map", OK, "--operator", OP, "--relays", "2", "--grid", "1e-300", "--save", "{dir}/m.npz"],
     "--max-memory"),
    # the tree's memory (tables and link costs) estimated before a tiny grid is tiled
    (GS, ["relay-tree", OK, "--operator", OP, "--unit", UNIT, "--relays", "2", "--grid", "0.01", "--force"],
     "--max-memory"),
    (GS, ["relay-tree", OK, "--operator", OP, "--unit", UNIT, "--relays", "0", "--grid", "0.01", "--force"],
     "--max-memory"),
    # coordinates far outside the world: one line, no numeric warnings before it
    (GS, ["relay-chain", OK, "--operator", "1e308,10", "--unit", UNIT, "--relays", "2"], "outside the boundary"),
    (GS, ["relay-chain", OK, "--operator", OP, "--unit", "1e308,1e308", "--relays", "2"], "outside the boundary"),
    (GS, ["relay-tree", OK, "--operator", OP, "--unit", "1e308,50", "--relays", "1"], "outside the boundary"),
    (GS, ["plan-path", OK, "--start", "1e308,10,0", "--goal", "150,100", "--iterations", "10"], "outside"),
    (GS, ["plan-path", OK, "--start", "10,10,0", "--goal=-1e308,1e308", "--iterations", "10"], "outside"),
    (GS, ["visibility", OK, "--at", "1e308,-1e308"], "outside"),
    (GS, ["check", OK, "--vehicle", "1e308,5"], "outside"),
    (GS, ["relay-map", OK, "--operator", OP, "--relays", "2", "--alpha", "0", "--save", "{dir}/m.npz"], "--alpha"),
    (GS, ["relay-map", OK, "--operator", OP, "--relays", "2", "--save", "{dir}/no/such/dir/m.npz"], "cannot write"),
    (GS, ["relay-chain", OK, "--operator", OP, "--unit", UNIT, "--relays", "2", "--range", "1e400"], "finite"),
    (GS, ["relay-tree", OK, "--operator", OP, *sum((["--unit", f"{20 + i},20"] for i in range(20)), []),
          "--relays", "2"], "units"),
    (GS, ["relay-tree", OK, "--operator", OP, "--unit", UNIT, "--relays", "30", "--method", "enumerate"], "enumerate"),
    (GS, ["check", OK], "no vehicles"),
    (GS, ["check", OK, "--vehicle", "10,10", "--range", "-5"], "> 0"),
    (GS, ["place", OK, "--unit", "10,10", "--vehicles", "0"], "--vehicles"),
    (GS, ["place", OK, "--unit", "10,10", "--vehicles", "99999999999"], "--vehicles"),
    # saved maps
    *[(GS, ["relay-chain", "--map", "{%s}" % m, "--unit", UNIT, "--relays", "1"], needle)
      for m, needle in [("map_garbage.npz", "npz"), ("map_text.npz", "npz"), ("map_pickle.npz", "objects"),
                        ("map_empty.npz", "npz"), ("dir", "directory")]],
    # state files
    *[(GS, [cmd, OK, "--state", "{%s}" % st], needle)
      for cmd in ("check", "recover", "place")
      for st, needle in [("state_deep.json", "nested"), ("state_nan.json", "non-finite"),
                         ("state_str.json", "number"), ("state_dict.json", "list"), ("state_big.json", "range"),
                         ("state_list.json", "object"), ("state_binary.json", "binary")]],
    (GS, ["place", OK, "--state", "{state_units.json}", "--vehicles", "3"], "--max-units"),
    # fleet: everything is checked before a connection is tried
    (GS, ["fleet", "status", "--once", "--config", "{gs_binary.toml}"], "binary"),
    (GS, ["fleet", "status", "--once", "--config", "{gs_connect5.toml}"], "connect"),
    (GS, ["fleet", "status", "--once", "--config", "{gs_port.toml}"], "port"),
    (GS, ["fleet", "status", "--once", "--config", "{gs_host.toml}"], "IPv4"),
    (GS, ["fleet", "status", "--once", "--config", "{gs_mode.toml}"], "mode"),
    (GS, ["fleet", "status", "--once", "--config", "{gs_deep.toml}"], "nested"),
    (GS, ["fleet", "status", "--once", "--config", "{gs_nan.toml}"], "range"),
    (GS, ["fleet", "status", "--once", "--config", "{gs_fleet_int.toml}"], "fleet"),
    (GS, ["fleet", "status", "--once", "--config", "{gs_clock_origin.toml}"], "origin_unix"),
    (GS, ["fleet", "goto", "1", "3,4", "--config", "{gs_clock_zero.toml}"], "clock.speedup"),
    (GS, ["fleet", "status", "--once", "--config", "{dir}"], "directory"),
    *[(GS, ["fleet", "status", "--once", "--fleet", "f", "--key-file", "{%s}" % k], needle)
      for k, needle in [("key_binary", "binary"), ("key_latin1", "UTF-8"), ("key_short", "key"),
                        ("key_empty", "key")]],
    (GS, ["fleet", "status", "--once", "--fleet", "f", "--key-file", "{key_good}", "--connect",
          "tcp/127.0.0.1:99999"], "port"),
    (GS, ["fleet", "status", "--once", "--fleet", "f", "--key-file", "{key_good}", "--connect",
          "tcp/999.1.1.1:7447"], "IPv4"),
    (GS, ["fleet", "status", "--once", "--fleet", "f", "--key-file", "{key_good}", "--connect", "7447"], "tcp"),
    (GS, ["fleet", "status", "--once", "--fleet", "f", "--key-file", "{key_good}", "--listen",
          "tcp/203.0.113.9:7447"], "listen"),
    (GS, ["fleet", "status", "--fleet", "f", "--key-file", "{key_good}", "--duration", "1e308"], "--duration"),
    (GS, ["fleet", "goto", "1", "3,4", "--fleet", "f", "--key-file", "{key_good}", "--expiry", "1e308"], "--expiry"),
    (GS, ["fleet", "goto", "1", *(f"{i},1" for i in range(766)), "--fleet", "f", "--key-file", "{key_good}"],
     "waypoints"),
    (GS, ["fleet", "goto", "70000", "3,4", "--fleet", "f", "--key-file", "{key_good}"], "vehicle"),
    (GS, ["fleet", "goto", "1", "3e30,4", "--fleet", "f", "--key-file", "{key_good}"], "origin"),
    (GS, ["fleet", "goto", "1", "3,4", "--sender", "-1", "--fleet", "f", "--key-file", "{key_good}"], "--sender"),
    # safety
    *[(GS, ["safety", "{%s}" % f, "--plans"], needle)
      for f, needle in [("gs_binary.toml", "binary"), ("gs_deep.toml", "nested"), ("gs_nan.toml", "range"),
                        ("dir", "directory"), ("gs_fifo.toml", "regular file"), ("empty.geojson", "boundary")]],
    (GS, ["safety", "select", "{binary.geojson}"], "binary"),
    (GS, ["safety", "select", "{state_fifo.json}"], "regular file"),
    (GS, ["safety", "select", "{truncated.geojson}"], "header"),
    # plan-path
    (GS, ["plan-path", OK, "--start", "10,10,0", "--goal", "150,100,1e308", "--iterations", "10"], "radius"),
    (GS, ["plan-path", OK, "--start", "10,10,0", "--goal", "150,100", "--iterations", "10", "--seed", "-1"], "seed"),
    (GS, ["plan-path", OK, "--start", "10,10,nan", "--goal", "150,100", "--iterations", "10"], "finite"),
    # the simulators
    (SIM, ["vehicle", "--home", "95,8", "--listen", "tcp:127.0.0.1:0"], "lat"),
    (SIM, ["vehicle", "--home", "47,8", "--listen", "tcp:127.0.0.1:99999"], "port"),
    (SIM, ["vehicle", "--home", "47,8", "--listen", "tcp:999.1.1.1:5760"], "999.1.1.1"),
    (SIM, ["vehicle", "--home", "47,8", "--listen", "tcp:127.0.0.1:0", "--sysid", "0"], "--sysid"),
    (SIM, ["vehicle", "--home", "47,8", "--listen", "tcp:127.0.0.1:\u00b2"], "--listen"),
    (SIM, ["vehicle", "--home", "47,8", "--listen", "tcp:127.0.0.1:\u0663"], "--listen"),
    (SIM, ["vehicle", "--home", "47,8", "--listen", "tcp:127.0.0.1:0", "--yaw", "nan"], "--yaw"),
    (SIM, ["vehicle", "--home", "47,8", "--listen", "tcp:127.0.0.1:0", "--heading", "inf"], "--heading"),
    (SIM, ["vehicle", "--home", "47,8", "--listen", "tcp:127.0.0.1:0", "--speedup", "1e308"], "--speedup"),
    (SIM, ["vehicle", "--home", "47,8", "--listen", "tcp:127.0.0.1:0", "--max-speed", "1e308"], "--max-speed"),
    (SIM, ["vehicle", "--home", "47,8", "--listen", "tcp:127.0.0.1:0", "--max-turn-rate", "1e308"], "--max-turn-rate"),
    (SIM, ["vehicle", "--home", "47,8", "--listen", "tcp:127.0.0.1:0", "--wp-radius", "1e308"], "--wp-radius"),
    (SIM, ["vehicle", "--home", "47,8", "--listen", "tcp:127.0.0.1:0", "--arm-delay", "-5"], "--arm-delay"),
    (SIM, ["radio", "--modules", "0"], "modules"),
    (SIM, ["radio", "--modules", "2", "--world", "{nan.geojson}"], "non-finite"),
    (SIM, ["radio", "--modules", "2", "--world", "{fifo.geojson}"], "regular file"),
    (SIM, ["radio", "--modules", "2", "--range", "nan"], "range"),
    (SIM, ["radio", "--modules", "2", "--loss", "2"], "loss"),
    (SIM, ["radio", "--modules", "2", "--trace", "{binary.geojson}"], "trace"),
    (SIM, ["demo", "--relays", "0"], "--relays"),
    (SIM, ["demo", "--relays", "1000"], "--relays"),
    (SIM, ["demo", "--grid", "nan"], "finite"),
    (SIM, ["demo", "--speedup", "1e308"], "--speedup"),
    (SIM, ["demo", "--range", "1"], "--range"),
    (SIM, ["demo", "--world", "{fifo.geojson}"], "regular file"),
    (SIM, ["demo", "--world", "{nan.geojson}"], "non-finite"),
    # the rover's configuration
    *[(ROVER, ["--config", "{%s}" % c], needle)
      for c, needle in [("gs_binary.toml", "binary"), ("gs_deep.toml", "nested"), ("gs_connect5.toml", "connect"),
                        ("dir", "directory")]],
]

#: cases that could exhaust memory or hang: subprocesses with 1 GB of address space and 10 s
SUBPROCESS = [
    (GS, ["visibility", "{zero.geojson}", "--at", "5,5"], "regular file"),
    (GS, ["visibility", "{fifo.geojson}", "--at", "5,5"], "regular file"),
    (GS, ["visibility", "{many_vertices.geojson}", "--at", "50,50"], "--max-vertices"),
    (GS, ["visibility", "{alias_bomb.yaml}", "--at", "5,5"], "anchors"),
    (GS, ["visibility", "{zero_image.yaml}", "--at", "5,5"], "regular file"),
    (GS, ["visibility", "{fifo_image.yaml}", "--at", "5,5"], "regular file"),
    (GS, ["check", OK, "--state", "{state_zero.json}"], "regular file"),
    (GS, ["check", OK, "--state", "{state_fifo.json}"], "regular file"),
    (GS, ["relay-chain", "--map", "{map_bomb.npz}", "--unit", UNIT, "--relays", "1", "--max-memory", "0.5"],
     "unpacked"),
    (GS, ["relay-chain", "--map", "{map_zero.npz}", "--unit", UNIT, "--relays", "1"], "regular file"),
    (GS, ["relay-map", OK, "--operator", OP, "--relays", "1000000", "--save", "{dir}/m.npz"], "--relays"),
    (GS, ["relay-map", OK, "--operator", OP, "--relays", "3", "--grid", "0.01", "--force", "--save", "{dir}/m.npz"],
     "memory"),
    (GS, ["place", OK, "--state", "{state_units.json}", "--vehicles", "3"], "units"),
    (GS, ["plan-path", OK, "--start", "10,10,0", "--goal", "150,100", "--iterations", "100000000"], "iterations"),
    (GS, ["fleet", "status", "--once", "--config", "{gs_zero.toml}"], "regular file"),
    (GS, ["safety", "{gs_zero.toml}", "--plans"], "regular file"),
    (GS, ["fleet", "status", "--once", "--config", "{gs_fifo.toml}"], "regular file"),
    (GS, ["fleet", "status", "--once", "--fleet", "f", "--key-file", "{key_zero}"], "regular file"),
    (GS, ["fleet", "status", "--once", "--fleet", "f", "--key-file", "{key_fifo}"], "regular file"),
    (ROVER, ["--config", "{gs_zero.toml}"], "regular file"),
    (ROVER, ["--config", "{gs_fifo.toml}"], "regular file"),
]

#: cases whose fix belongs to code this suite does not own yet; they run, and may fail
PENDING = {
}


def _pending(prog: str, argv: list[str]) -> str | None:
    words = " ".join(argv)
    for key, why in PENDING.items():
        head = key[0]
        if (prog == ROVER and head == "--config") or (argv and argv[0] == head and all(k in words for k in key[1:])):
            return why
    return None


def _argv(argv: list[str], corpus: dict[str, str]) -> list[str]:
    import re

    return [re.sub(r"\{([^{}]+)\}", lambda m: corpus[m.group(1)], a) for a in argv]


def _id(case) -> str:
    prog, argv, _ = case
    short = " ".join(a if len(a) < 30 else a[:12] + "…" for a in argv[:6])
    return f"{prog.split('.')[0]}:{short}"[:90]


def _maybe_pending(prog, argv, run):
    why = _pending(prog, argv)
    if why is None:
        run()
        return
    try:
        run()
    except Exception:  # a traceback in process, or a failed assertion
        pytest.xfail(f"not yet refused cleanly: {why}")


@pytest.mark.parametrize("case", IN_PROCESS, ids=[_id(c) for c in IN_PROCESS])
def test_bad_input_in_process(case, corpus, monkeypatch):
    prog, argv, needle = case
    monkeypatch.delenv("SIGHTLINK_FLEET_KEY", raising=False)
    args = _argv(argv, corpus)
    if prog == ROVER:  # the rover's daemon reads its file before anything else; run it as a process
        _maybe_pending(prog, argv, lambda: _check_subprocess(prog, args, needle))
        return

    def run():  # a hang is caught by the suite's timeout, not by a wall-clock assertion
        proc = run_main(*args, prog=prog)
        assert_user_error(proc, needle)

    _maybe_pending(prog, argv, run)


@pytest.mark.slow
@pytest.mark.parametrize("case", SUBPROCESS, ids=[_id(c) for c in SUBPROCESS])
def test_bad_input_subprocess(case, corpus):
    prog, argv, needle = case
    _maybe_pending(prog, argv, lambda: _check_subprocess(prog, _argv(argv, corpus), needle))


def _limits() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (LIMIT_AS, LIMIT_AS))


def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if k != "SIGHTLINK_FLEET_KEY"}
    # one BLAS thread: each thread's buffers count against the address-space limit
    env.update(MPLBACKEND="Agg", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    return env


def _check_subprocess(prog: str, argv: list[str], needle: str) -> None:
    try:
        proc = subprocess.run([sys.executable, "-m", prog, *argv], capture_output=True, text=True,
                              timeout=TIMEOUT, env=_env(), preexec_fn=_limits, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"no answer within {TIMEOUT:g} s: {' '.join(argv)[:200]}") from None
    assert_user_error(proc, needle)


# ------------------------------------------------------------------------- Ctrl-C
# `busy`: a line each command writes once it is into its work (imports done, computing or waiting)
@pytest.mark.slow
@pytest.mark.parametrize("prog, argv, busy", [
    (GS, ["-v", "relay-map", "urban", "--operator", OP, "--relays", "400", "--grid", "2.5", "--save",
          "{dir}/slow.npz"], "layer 2,"),
    (GS, ["-v", "fleet", "goto", "7", "3,4", "--fleet", "f", "--key-file", "{key_good}", "--listen",
          "tcp/127.0.0.1:0", "--reply-timeout", "600"], "zenoh session"),
    (GS, ["-v", "fleet", "status", "--fleet", "f", "--key-file", "{key_good}", "--listen", "tcp/127.0.0.1:0"],
     "zenoh session"),
    (SIM, ["vehicle", "--home", "47,8", "--listen", "tcp:127.0.0.1:0"], "listening"),
])
def test_ctrl_c_ends_a_command_with_130(prog, argv, busy, corpus):
    """A real SIGINT while the command works (or waits): it ends at once, with 130 and one line.

    The signal goes once the command says it is busy, however long a loaded machine takes to
    get there; the wait for its end is a hang guard, not a timing."""
    import threading

    args = _argv(argv, corpus)
    proc = subprocess.Popen([sys.executable, "-m", prog, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=_env(), stdin=subprocess.DEVNULL)
    lines: list[str] = []
    ready = threading.Event()

    def read() -> None:
        for line in proc.stdout:
            lines.append(line)
            if busy in line:
                ready.set()
        ready.set()  # the command ended

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert ready.wait(120), f"never busy: {''.join(lines)[-500:]}"
        if proc.poll() is not None:
            pytest.skip(f"finished before the signal: {proc.returncode} {''.join(lines)[-200:]}")
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(10)
    proc.stdout.close()
    out = "".join(lines)
    if prog == SIM:  # the simulator stops cleanly on SIGINT, as on SIGTERM
        assert code in (0, 130), out
    else:
        assert code == 130, out
        assert "Traceback" not in out and out.strip().splitlines()[-1].endswith("interrupted"), out
