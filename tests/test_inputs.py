"""The reading layer refuses what could hang, exhaust or crash a reader, with one clear line."""

from __future__ import annotations

import io
import math
import os
import zipfile

import numpy as np
import pytest
from hypothesis import given, strategies as st

from planning import inputs
from planning.errors import BadParameter, SightlinkError, TooLarge


def _one_line(exc: BaseException) -> str:
    msg = str(exc)
    assert "\n" not in msg and len(msg) < 400, msg
    return msg


def test_regular_file_read(tmp_path):
    p = tmp_path / "a.txt"
    p.write_bytes(b"hello")
    assert inputs.read_bytes(p, what="thing", max_bytes=5) == b"hello"
    with pytest.raises(SightlinkError, match="thing .*over the limit of 4 bytes"):
        inputs.read_bytes(p, what="thing", max_bytes=4)


@pytest.mark.parametrize("kind", ["fifo", "dir", "dev", "symlink-dev", "symlink-fifo", "missing"])
def test_non_regular_files_refused(tmp_path, kind):
    p = tmp_path / "x"
    if kind == "fifo":
        os.mkfifo(p)
    elif kind == "dir":
        p.mkdir()
    elif kind == "dev":
        p = "/dev/zero"
    elif kind == "symlink-dev":
        p.symlink_to("/dev/zero")
    elif kind == "symlink-fifo":
        os.mkfifo(tmp_path / "f")
        p.symlink_to(tmp_path / "f")
    with pytest.raises(SightlinkError) as err:
        inputs.read_text(p, what="world", max_bytes=1 << 20)
    msg = _one_line(err.value)
    assert msg.startswith("world ")
    assert ("no such file" in msg) if kind == "missing" else ("not a regular file" in msg or "directory" in msg)


@pytest.mark.parametrize("data", [b"\x00\x01\x02binary", b"caf\xe9", b"\xff\xfe"])
def test_binary_text_refused(tmp_path, data):
    p = tmp_path / "k"
    p.write_bytes(data)
    with pytest.raises(SightlinkError, match="key file .*(binary|not UTF-8)"):
        inputs.read_text(p, what="key file", max_bytes=100)


@pytest.mark.parametrize("text, match", [
    ("[" * 100000 + "]" * 100000, "nested deeper"),
    ("[" * 70 + "]" * 70, "nested deeper than 64"),
    ('{"a": NaN}', "non-finite"),
    ('{"a": 1e400}', "out of range"),
    ("[" + "9" * 401 + "]", "401 digits"),
    ('{"a": ', "not valid JSON"),
])
def test_json_refusals(tmp_path, text, match):
    p = tmp_path / "w.json"
    p.write_text(text)
    with pytest.raises(SightlinkError, match=match) as err:
        inputs.read_json(p, what="world", max_bytes=1 << 20)
    _one_line(err.value)


def test_json_depth_boundary(tmp_path):
    p = tmp_path / "w.json"
    p.write_text("[" * 64 + "]" * 64)
    assert inputs.read_json(p, what="w", max_bytes=1000) is not None


ALIAS_BOMB = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{chr(98 + i)}: &{chr(98 + i)} [" + ", ".join([f"*{chr(97 + i)}"] * 9) + "]\n" for i in range(8))


@pytest.mark.parametrize("text, match", [
    (ALIAS_BOMB, "anchors are not allowed"),
    ("image: *x\n", "aliases are not allowed|not valid YAML"),
    ("a: .nan\n", "non-finite"),
    ("a: " + "[" * 200 + "]" * 200, "nested deeper"),
    ("a: [1, 2\n", "not valid YAML"),
])
def test_yaml_refusals(tmp_path, text, match):
    p = tmp_path / "m.yaml"
    p.write_text(text)
    with pytest.raises(SightlinkError, match=match) as err:
        inputs.read_yaml(p, what="map", max_bytes=1 << 20)
    _one_line(err.value)


def test_yaml_plain(tmp_path):
    p = tmp_path / "m.yaml"
    p.write_text("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\n")
    assert inputs.read_yaml(p, what="map", max_bytes=1000)["resolution"] == 0.05


@pytest.mark.parametrize("text, match", [
    ("a = nan\n", "out of range"),
    ("a = inf\n", "out of range"),
    ("a = " + "[" * 100 + "]" * 100, "nested deeper"),
    ("a = = 1\n", "not valid TOML"),
])
def test_toml_refusals(tmp_path, text, match):
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(SightlinkError, match=match) as err:
        inputs.read_toml(p, what="config", max_bytes=1 << 20)
    _one_line(err.value)


def _npz(tmp_path, **arrays) -> str:
    p = tmp_path / "m.npz"
    np.savez_compressed(p, **arrays)
    return str(p)


def test_npz_roundtrip(tmp_path):
    a = np.arange(12.0).reshape(3, 4)
    got = inputs.read_npz(_npz(tmp_path, a=a, s=np.array("text")), what="map", max_bytes=1 << 20, max_inflated=1 << 20)
    assert np.array_equal(got["a"], a) and str(got["s"][()]) == "text"


def test_npz_bomb_refused_before_inflating(tmp_path):
    p = _npz(tmp_path, z=np.zeros(4_000_000))  # 32 MB of zeros, ~30 kB compressed
    assert os.path.getsize(p) < 100_000
    with pytest.raises(TooLarge) as err:
        inputs.read_npz(p, what="map", max_bytes=1 << 20, max_inflated=1 << 20)
    assert err.value.estimate == 32_000_000 + 128 or err.value.estimate > 32_000_000
    with pytest.raises(SightlinkError, match="inflate"):
        inputs.read_npz(p, what="map", max_bytes=1 << 20, max_inflated=1 << 30, max_ratio=100)


def test_npz_forged_header_refused(tmp_path):
    """A member whose header claims a shape far bigger than its entry."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": (10**8,)})
    buf.write(b"\x00" * 64)
    p = tmp_path / "f.npz"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("a.npy", buf.getvalue())
    with pytest.raises(SightlinkError, match="claims"):
        inputs.read_npz(p, what="map", max_bytes=1 << 20, max_inflated=1 << 20)


@pytest.mark.parametrize("data", [b"PK\x03\x04garbage", b"not a zip", b""])
def test_npz_corrupt(tmp_path, data):
    p = tmp_path / "c.npz"
    p.write_bytes(data)
    with pytest.raises(SightlinkError, match="not an .npz"):
        inputs.read_npz(p, what="map", max_bytes=1 << 20, max_inflated=1 << 20)


def test_npz_pickle_refused(tmp_path):
    p = tmp_path / "o.npz"
    np.savez(p, o=np.array([{"a": 1}], dtype=object))
    with pytest.raises(SightlinkError, match="objects"):
        inputs.read_npz(p, what="map", max_bytes=1 << 20, max_inflated=1 << 20)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, "1", None, True, [1], 10**400])
def test_finite_refuses(value):
    with pytest.raises(BadParameter) as err:
        inputs.finite(value, "speed")
    assert err.value.name == "speed"
    _one_line(err.value)


def test_finite_range():
    assert inputs.finite(3, "x", 0, 5) == 3.0
    with pytest.raises(BadParameter, match="x must be between 0 and 5"):
        inputs.finite(5.5, "x", 0, 5)
    with pytest.raises(BadParameter, match=">= 0"):
        inputs.finite(-1e-9, "x", lo=0)


@given(st.floats(allow_nan=True, allow_infinity=True), st.floats(-10, 10), st.floats(-10, 10))
def test_finite_agrees_with_definition(v, a, b):
    lo, hi = min(a, b), max(a, b)
    ok = math.isfinite(v) and lo <= v <= hi
    try:
        assert inputs.finite(v, "v", lo, hi) == v and ok
    except BadParameter:
        assert not ok


@pytest.mark.parametrize("value, ok", [(3, True), (3.0, True), (3.5, False), (True, False), ("3", False),
                                       (-1, False), (10**30, False), (np.int64(4), True), (math.nan, False)])
def test_whole(value, ok):
    if ok:
        assert inputs.whole(value, "seed", 0, 2**32 - 1) == int(value)
    else:
        with pytest.raises(BadParameter) as err:
            inputs.whole(value, "seed", 0, 2**32 - 1)
        assert err.value.name == "seed"
        _one_line(err.value)
