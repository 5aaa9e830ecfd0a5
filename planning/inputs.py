"""One safe way in for every file a user hands to sightlink.

Problem: a command line or a daemon reads worlds, maps, keys, configurations and saved state
that a user names. Any of them may be a FIFO (a read blocks for ever), a device such as
``/dev/zero`` (a read never ends), a directory, a binary file, JSON nested a million deep, a
YAML alias bomb, a zip bomb, or numbers that are not finite. This module is the only place
that opens such files: regular files only, a size limit checked before and during the read,
bounded nesting, YAML without aliases or anchors, ``.npz`` members checked in the zip
directory before they are inflated, and validators for the numbers read.

Every refusal is a :class:`planning.errors.SightlinkError` whose one-line message names
*what* was being read (``"world"``, ``"key file"``, ...) or the field. Cost: one ``fstat`` and
one bounded read, O(size); the nesting and finiteness walk is O(number of values).

This is plumbing, not an algorithm of the dissertation; it is in ``planning`` so that every
layer above (comms, rover, unit, groundstation) can use it without an upward import.
"""

from __future__ import annotations

import io
import json
import math
import numbers
import os
import stat
import zipfile
from typing import TYPE_CHECKING, Any

from planning.errors import BadParameter, SightlinkError, TooLarge

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "finite",
    "file_kind",
    "read_bytes",
    "read_gzip_text",
    "read_json",
    "read_npz",
    "read_text",
    "read_toml",
    "read_yaml",
    "whole",
]

#: longest error detail quoted from a parser (a YAML bomb's message can be megabytes)
_DETAIL = 160
#: integer literals longer than this are refused (float() of them overflows)
_MAX_DIGITS = 300


def _short(text: object) -> str:
    line = (str(text).splitlines() or [""])[0]
    return line if len(line) <= _DETAIL else line[:_DETAIL] + "…"


def file_kind(mode: int) -> str:
    """What a `stat` mode says a path is, for an error message ("a directory", "a FIFO (named
    pipe)", ...)."""
    for test, kind in ((stat.S_ISDIR, "a directory"), (stat.S_ISREG, "a regular file"),
                       (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a device"),
                       (stat.S_ISBLK, "a device"), (stat.S_ISSOCK, "a socket"), (stat.S_ISLNK, "a symbolic link")):
        if test(mode):
            return kind
    return "of an unknown kind"


def read_bytes(path: str | os.PathLike, *, what: str, max_bytes: int) -> bytes:
    """The contents of the regular file `path`, at most `max_bytes` long.

    The file is opened non-blocking (so a FIFO without a writer does not hang) and checked with
    ``fstat`` on the open descriptor (so a symlink to ``/dev/zero`` or a FIFO is seen for what it
    is, with no race between the check and the read); the read itself stops after
    ``max_bytes + 1`` bytes, so a file that grows while it is read is refused too.

    Raises :class:`SightlinkError` naming `what` and the path.
    """
    name = os.fspath(path)
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(name, flags)
    except FileNotFoundError:
        raise SightlinkError(f"{what} {name}: no such file") from None
    except IsADirectoryError:
        raise SightlinkError(f"{what} {name}: is a directory, not a file") from None
    except PermissionError:
        raise SightlinkError(f"{what} {name}: permission denied") from None
    except (OSError, ValueError) as exc:  # ValueError: an embedded NUL in the name
        raise SightlinkError(f"{what} {name}: cannot open ({_short(getattr(exc, 'strerror', None) or exc)})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise SightlinkError(f"{what} {name}: is {file_kind(st.st_mode)}, not a regular file")
        if st.st_size > max_bytes:
            raise SightlinkError(f"{what} {name}: {st.st_size} bytes, over the limit of {max_bytes} bytes")
        chunks, left = [], max_bytes + 1
        while left > 0:
            try:
                chunk = os.read(fd, min(left, 1 << 20))
            except OSError as exc:
                raise SightlinkError(f"{what} {name}: unreadable ({_short(exc.strerror or exc)})") from None
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
        data = b"".join(chunks)
        if len(data) > max_bytes:
            raise SightlinkError(f"{what} {name}: over the limit of {max_bytes} bytes")
        return data
    finally:
        os.close(fd)


def read_text(path: str | os.PathLike, *, what: str, max_bytes: int) -> str:
    """The UTF-8 text of a regular file (see :func:`read_bytes`); a binary file is refused."""
    return _utf8(read_bytes(path, what=what, max_bytes=max_bytes), f"{what} {os.fspath(path)}")


def _utf8(data: bytes, where: str) -> str:
    if b"\x00" in data:
        raise SightlinkError(f"{where}: binary data, not a text file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SightlinkError(f"{where}: not UTF-8 text (byte {exc.start})") from None
    return text[1:] if text.startswith("\ufeff") else text


def read_gzip_text(path: str | os.PathLike, *, what: str, max_bytes: int, max_inflated: int) -> str:
    """The UTF-8 text inside a gzip file: at most `max_bytes` compressed, `max_inflated` unpacked.

    The stream is inflated in bounded steps and refused as soon as it passes `max_inflated`, so a
    gzip bomb never allocates more than that. Concatenated gzip members (``cat a.gz b.gz``) are
    one stream, as gzip(1) reads them; a truncated or corrupt stream is refused.
    """
    import zlib

    data = read_bytes(path, what=what, max_bytes=max_bytes)
    where = f"{what} {os.fspath(path)}"
    if data[:2] != b"\x1f\x8b":
        raise SightlinkError(f"{where}: not a gzip file")
    out, size = [], 0
    try:
        while data:
            d = zlib.decompressobj(wbits=16 + zlib.MAX_WBITS)
            chunk = d.decompress(data, 1 << 20)
            while True:
                size += len(chunk)
                if size > max_inflated:
                    raise SightlinkError(f"{where}: unpacks to more than {max_inflated} bytes, over the limit")
                out.append(chunk)
                if d.eof or not d.unconsumed_tail:
                    break
                chunk = d.decompress(d.unconsumed_tail, 1 << 20)
            if not d.eof:
                raise SightlinkError(f"{where}: gzip stream ends early (truncated?)")
            data = d.unused_data.lstrip(b"\x00")  # members may be padded with zeros
    except zlib.error as exc:
        raise SightlinkError(f"{where}: corrupt gzip data ({_short(exc)})") from None
    return _utf8(b"".join(out), where)


def _check_tree(obj: Any, where: str, max_depth: int) -> None:
    """Refuse nesting deeper than `max_depth` and non-finite floats, without recursion."""
    stack = [(obj, 1)]
    while stack:
        v, depth = stack.pop()
        if isinstance(v, dict):
            children = v.values()
        elif isinstance(v, (list, tuple)):
            children = v
        else:
            if isinstance(v, float) and not math.isfinite(v):
                raise SightlinkError(f"{where}: non-finite number {v}")
            continue
        if depth > max_depth:
            raise SightlinkError(f"{where}: nested deeper than {max_depth} levels")
        stack.extend((c, depth + 1) for c in children)


def _json_int(s: str) -> int:
    if len(s) > _MAX_DIGITS:
        raise ValueError(f"a number with {len(s)} digits")
    return int(s)


def _json_float(s: str) -> float:
    f = float(s)
    if not math.isfinite(f):
        raise ValueError(f"number {s[:40]} is out of range")
    return f


def _json_constant(name: str) -> float:
    raise ValueError(f"non-finite number {name}")


def loads_json(text: str, *, what: str, max_depth: int = 64) -> Any:
    """Parse JSON text with bounded nesting, finite numbers and short integers only."""
    try:
        obj = json.loads(text, parse_int=_json_int, parse_float=_json_float, parse_constant=_json_constant)
    except RecursionError:
        raise SightlinkError(f"{what}: nested deeper than {max_depth} levels") from None
    except json.JSONDecodeError as exc:
        raise SightlinkError(f"{what}: not valid JSON (truncated or corrupt?) at line {exc.lineno} "
                             f"column {exc.colno}") from None
    except ValueError as exc:
        raise SightlinkError(f"{what}: {_short(exc)}") from None
    _check_tree(obj, what, max_depth)
    return obj


def read_json(path: str | os.PathLike, *, what: str, max_bytes: int, max_depth: int = 64) -> Any:
    """A JSON file: UTF-8, at most `max_bytes`, nested at most `max_depth`, finite numbers."""
    text = read_text(path, what=what, max_bytes=max_bytes)
    return loads_json(text, what=f"{what} {os.fspath(path)}", max_depth=max_depth)


def loads_toml(text: str, *, what: str, max_depth: int = 64) -> dict:
    """Parse TOML text with bounded nesting and finite numbers (``nan``/``inf`` refused)."""
    import tomllib

    try:
        obj = tomllib.loads(text, parse_float=_json_float)
    except RecursionError:
        raise SightlinkError(f"{what}: nested deeper than {max_depth} levels") from None
    except tomllib.TOMLDecodeError as exc:
        raise SightlinkError(f"{what}: not valid TOML ({_short(exc)})") from None
    except ValueError as exc:
        raise SightlinkError(f"{what}: {_short(exc)}") from None
    _check_tree(obj, what, max_depth)
    return obj


def read_toml(path: str | os.PathLike, *, what: str, max_bytes: int, max_depth: int = 64) -> dict:
    """A TOML file: UTF-8, at most `max_bytes`, nested at most `max_depth`, finite numbers."""
    text = read_text(path, what=what, max_bytes=max_bytes)
    return loads_toml(text, what=f"{what} {os.fspath(path)}", max_depth=max_depth)


def _yaml_loader():
    """A safe YAML loader that refuses aliases and anchors outright (no alias bombs)."""
    from planning.extras import need

    yaml = need("yaml", "reading YAML")

    class NoAliasLoader(yaml.SafeLoader):
        def compose_node(self, parent, index):  # noqa: D401 - PyYAML hook
            event = self.peek_event()
            if isinstance(event, yaml.AliasEvent):
                raise yaml.YAMLError(f"aliases are not allowed (line {event.start_mark.line + 1})")
            if getattr(event, "anchor", None) is not None:
                raise yaml.YAMLError(f"anchors are not allowed (line {event.start_mark.line + 1})")
            return super().compose_node(parent, index)

    return NoAliasLoader, yaml.YAMLError


def loads_yaml(text: str, *, what: str, max_depth: int = 64) -> Any:
    """Parse YAML text safely: no aliases or anchors, bounded nesting, finite numbers."""
    loader_cls, yaml_error = _yaml_loader()
    loader = loader_cls(text)
    try:
        obj = loader.get_single_data()
    except RecursionError:
        raise SightlinkError(f"{what}: nested deeper than {max_depth} levels") from None
    except yaml_error as exc:
        raise SightlinkError(f"{what}: not valid YAML ({_short(exc)})") from None
    except ValueError as exc:  # e.g. an integer too long for int()
        raise SightlinkError(f"{what}: {_short(exc)}") from None
    finally:
        loader.dispose()
    _check_tree(obj, what, max_depth)
    return obj


def read_yaml(path: str | os.PathLike, *, what: str, max_bytes: int, max_depth: int = 64) -> Any:
    """A YAML file, read with :func:`loads_yaml`'s rules."""
    text = read_text(path, what=what, max_bytes=max_bytes)
    return loads_yaml(text, what=f"{what} {os.fspath(path)}", max_depth=max_depth)


def read_npz(path: str | os.PathLike, *, what: str, max_bytes: int, max_inflated: int,
             max_ratio: float = 1100.0, members: int = 64) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` file, each member checked in the zip directory before inflating.

    The compressed file is at most `max_bytes`; the members' declared sizes add up to at most
    `max_inflated` bytes, each member's declared size over its compressed size is at most
    `max_ratio` (zlib cannot honestly exceed about 1032), and each array's header shape fits in
    its declared size, so neither a zip bomb nor a forged array header can allocate more than
    `max_inflated`. Object arrays (pickles) are refused.
    """
    import numpy as np  # here: a daemon's configuration reads files without it

    data = read_bytes(path, what=what, max_bytes=max_bytes)
    where = f"{what} {os.fspath(path)}"
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, OSError, ValueError, EOFError):
        raise SightlinkError(f"{where}: not an .npz archive (truncated or corrupt?)") from None
    with zf:
        infos = zf.infolist()
        if len(infos) > members:
            raise SightlinkError(f"{where}: {len(infos)} members, more than {members}")
        total = sum(i.file_size for i in infos)
        if total > max_inflated:
            raise TooLarge(f"{what} unpacked", total, max_inflated, "bytes", hint="the file is not one sightlink writes")
        out: dict[str, np.ndarray] = {}
        for info in infos:
            if info.file_size > max(info.compress_size, 1) * max_ratio:
                raise SightlinkError(f"{where}: member {info.filename!r} would inflate "
                                     f"{info.file_size / max(info.compress_size, 1):.0f}-fold (a zip bomb?)")
            key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            try:
                with zf.open(info) as fp:
                    version = np.lib.format.read_magic(fp)
                    if version == (1, 0):
                        shape, _, dtype = np.lib.format.read_array_header_1_0(fp)
                    else:
                        shape, _, dtype = np.lib.format.read_array_header_2_0(fp)
                    if dtype.hasobject:
                        raise SightlinkError(f"{where}: member {key!r} holds Python objects, refused")
                    need = math.prod(shape) * dtype.itemsize
                    if need > info.file_size:
                        raise SightlinkError(f"{where}: member {key!r} claims {need} bytes in a "
                                             f"{info.file_size}-byte entry")
                with zf.open(info) as fp:
                    out[key] = np.lib.format.read_array(fp, allow_pickle=False)
            except SightlinkError:
                raise
            except Exception as exc:  # zipfile, numpy format errors, CRC: all "corrupt"
                raise SightlinkError(f"{where}: member {key!r} is unreadable ({type(exc).__name__}: "
                                     f"{_short(exc)})") from None
        return out


# ------------------------------------------------------------------ validators
def finite(value: Any, name: str, lo: float | None = None, hi: float | None = None) -> float:
    """`value` as a finite float in ``[lo, hi]``; bools, strings and non-numbers are refused.

    Raises :class:`BadParameter` naming `name`.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise BadParameter(name, value, "a number")
    try:
        f = float(value)
    except (OverflowError, ValueError):
        raise BadParameter(name, _clip(value), "a finite number") from None
    if not math.isfinite(f):
        raise BadParameter(name, value, "a finite number")
    if lo is not None and f < lo:
        raise BadParameter(name, value, _range(lo, hi))
    if hi is not None and f > hi:
        raise BadParameter(name, value, _range(lo, hi))
    return f


def whole(value: Any, name: str, lo: int | None = None, hi: int | None = None) -> int:
    """`value` as an int in ``[lo, hi]``; an integral float (``3.0``) is accepted, bools are not."""
    if isinstance(value, bool):
        raise BadParameter(name, value, "a whole number")
    if isinstance(value, numbers.Integral):
        i = int(value)
    elif isinstance(value, numbers.Real) and math.isfinite(float(value)) and float(value).is_integer():
        i = int(value)
    else:
        raise BadParameter(name, _clip(value), "a whole number")
    if (lo is not None and i < lo) or (hi is not None and i > hi):
        raise BadParameter(name, _clip(i), _range(lo, hi))
    return i


def _clip(value: Any) -> Any:
    """A value short enough to quote in one line."""
    s = repr(value)
    return value if len(s) <= 40 else s[:37] + "..."


def _range(lo, hi) -> str:
    if lo is not None and hi is not None:
        return f"between {lo:g} and {hi:g}"
    if lo is not None:
        return f">= {lo:g}"
    return f"<= {hi:g}"
