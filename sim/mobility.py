"""Unit mobility in free space: random waypoint and nomadic groups, BonnMotion files, traces.

Problem: the recovery experiments of the dissertation (§3.8.2) move the units with
BonnMotion's random waypoint and nomadic models; here the same models run inside a world's
free space E, so that no unit ever stands in or walks through an obstacle.

Models (parameters as BonnMotion names them, in our words):

- Random waypoint: a unit picks a destination uniformly in E among the points it sees (a
  straight walk must stay in E, so a destination it cannot see is drawn again), walks to it
  at a speed uniform in [min_speed, max_speed], pauses for a time uniform in [0, max_pause],
  and repeats. Conditioning BonnMotion's uniform destination on being visible is the only
  change.
- Nomadic: units form groups around a reference point that moves by random waypoint. While
  the reference point pauses, every member roams by random waypoint within `max_dist` of it,
  among points the reference point sees (a roaming leg must end before the pause does); when
  the reference point moves, every member moves with it keeping its offset, or, where that
  translated walk would leave E, walks to the reference point, along its leg, and stops on
  its destination (within the same time, so up to (max_dist + leg) / leg times the group's
  speed; legs shorter than `max_dist` are not drawn, so at most twice).

Every walk is a straight segment between waypoints whose line of sight is checked by
`planning.visibility.visible_pairs`, so positions interpolated along it stay in E.
Motion is stored as BonnMotion stores it: per unit, waypoints (t, x, y) reached at t, with a
pause written as a repeated position. `write_movements` / `read_movements` handle BonnMotion's
`.movements` text (one line per unit, "t x y t x y ...") and `.movements.gz`, the gzipped form
BonnMotion writes; a 3-D file (t x y z, marked by a first line ``#3D`` or by ``J=3D`` in the
scenario's `.params`, as BonnMotion marks it) is read as such, its z dropped. Numbers are
written exactly (shortest round-trip form), so read(write(m)) == m. `check_movements` refuses
motion that leaves free space — a waypoint in an obstacle, or a walk between two free
waypoints that crosses one — naming the unit, the time and the obstacle. `trace_rows`
samples positions every 0.5 s as (t, kind, id, x, y) rows for `write_trace` (CSV `t,kind,id,x,y`).

Complexity: O(W) waypoints per unit, each drawn with a batch of 64 candidates and one
vectorised LoS test (expected O(area(E) / area(V(p))) batches); sampling a trace is
O(units · samples · log W).
"""

from __future__ import annotations

import csv
import gzip
import io
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import shapely

from planning.errors import BadParameter, SightlinkError
from planning.inputs import read_gzip_text, read_text
from planning.visibility import visible_pairs
from planning.world import World

__all__ = ["Movement", "random_waypoint", "nomadic", "positions_at", "write_movements", "read_movements",
           "format_movements", "parse_movements", "check_movements", "movements_base", "trace_rows",
           "write_trace", "TRACE_STEP_S", "MAX_MOVEMENTS_BYTES"]

#: spacing of trace samples, simulated seconds
TRACE_STEP_S = 0.5
_BATCH = 64
_TRIES = 200


@dataclass(frozen=True, eq=False)
class Movement:
    """One unit's motion: `waypoints` (k, 3) rows (t, x, y), t non-decreasing; linear between."""

    node: int
    waypoints: np.ndarray

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Movement) and self.node == other.node and \
            self.waypoints.shape == other.waypoints.shape and bool(np.array_equal(self.waypoints, other.waypoints))

    def __hash__(self) -> int:
        return hash((self.node, self.waypoints.tobytes()))

    def position(self, t: float | np.ndarray) -> np.ndarray:
        """Position(s) at time(s) t: (2,) or (len(t), 2); clamped to the first and last waypoint."""
        w = self.waypoints
        tt = np.atleast_1d(np.asarray(t, float))
        # the last waypoint at or before t, then interpolate to the next (pauses repeat positions)
        k = np.clip(np.searchsorted(w[:, 0], tt, side="right") - 1, 0, len(w) - 1)
        k1 = np.minimum(k + 1, len(w) - 1)
        span = w[k1, 0] - w[k, 0]
        with np.errstate(invalid="ignore", divide="ignore"):
            f = np.where(span > 0, np.clip((tt - w[k, 0]) / span, 0.0, 1.0), 0.0)
        out = w[k, 1:] + f[:, None] * (w[k1, 1:] - w[k, 1:])
        return out[0] if np.ndim(t) == 0 else out

    def legs(self) -> np.ndarray:
        """(k-1, 5) rows (t0, t1, length, speed, moving) of the walks and pauses between waypoints."""
        w = self.waypoints
        dt = np.diff(w[:, 0])
        length = np.hypot(*np.diff(w[:, 1:], axis=0).T)
        with np.errstate(invalid="ignore", divide="ignore"):
            speed = np.where(dt > 0, length / np.where(dt > 0, dt, 1.0), np.where(length > 0, np.inf, 0.0))
        return np.c_[w[:-1, 0], w[1:, 0], length, speed, length > 0]


# ------------------------------------------------------------------ sampling in free space


class _Sampler:
    """Draws points of free space that see a given point (and lie within a disc)."""

    def __init__(self, world: World, rng: np.random.Generator) -> None:
        self.world, self.rng = world, rng
        self.lo = np.array(world.bounds[:2], float)
        self.hi = np.array(world.bounds[2:], float)

    def free(self, n: int = 1) -> np.ndarray:
        out = np.zeros((0, 2))
        for _ in range(_TRIES):
            p = self.rng.uniform(self.lo, self.hi, (max(_BATCH, 4 * n), 2))
            out = np.vstack([out, p[self.world.contains(p)]])
            if len(out) >= n:
                return out[:n]
        raise SightlinkError(f"world '{self.world.name}' has too little free space to place units")

    def seen_from(self, p: np.ndarray, also: np.ndarray | None = None, centre: np.ndarray | None = None,
                  radius: float | None = None, min_dist: float = 0.0) -> np.ndarray | None:
        """A point that sees `p` (and `also`, if given), inside the disc (centre, radius) if
        given, at least `min_dist` from `p`; None after `_TRIES` batches."""
        for _ in range(_TRIES):
            if centre is None:
                cand = self.rng.uniform(self.lo, self.hi, (_BATCH, 2))
            else:
                r = radius * np.sqrt(self.rng.random(_BATCH))
                a = self.rng.uniform(0.0, 2 * math.pi, _BATCH)
                cand = centre + np.c_[r * np.cos(a), r * np.sin(a)]
            cand = cand[np.hypot(*(cand - p).T) >= min_dist]
            cand = cand[self.world.contains(cand)] if len(cand) else cand
            if not len(cand):
                continue
            ok = visible_pairs(self.world, np.repeat(p[None], len(cand), 0), cand)
            if also is not None and ok.any():
                idx = np.flatnonzero(ok)
                ok[idx] = visible_pairs(self.world, np.repeat(also[None], len(idx), 0), cand[idx])
            if ok.any():
                return cand[int(np.flatnonzero(ok)[0])]
        return None


def _check(min_speed: float, max_speed: float, max_pause: float, duration: float) -> None:
    if not (math.isfinite(min_speed) and 0 < min_speed <= max_speed and math.isfinite(max_speed)):
        raise BadParameter("min_speed, max_speed", (min_speed, max_speed), "finite with 0 < min_speed <= max_speed")
    if not (math.isfinite(max_pause) and max_pause >= 0):
        raise BadParameter("max_pause", max_pause, "a finite number >= 0")
    if not (math.isfinite(duration) and duration > 0):
        raise BadParameter("duration", duration, "a finite number > 0")


def _walk(points: list[list[float]], to: np.ndarray, t: float) -> None:
    points.append([t, float(to[0]), float(to[1])])


def random_waypoint(world: World, n: int, duration: float, *, min_speed: float = 0.5, max_speed: float = 1.5,
                    max_pause: float = 10.0, seed: int = 0, ids: Sequence[int] | None = None,
                    start: np.ndarray | None = None) -> tuple[Movement, ...]:
    """`n` units walking by random waypoint in free space for `duration` seconds.

    `start` (n, 2) fixes where they begin (default: uniform in free space).
    """
    _check(min_speed, max_speed, max_pause, duration)
    rng = np.random.default_rng(seed)
    sampler = _Sampler(world, rng)
    ids = list(range(n)) if ids is None else [int(i) for i in ids]
    if len(ids) != n:
        raise BadParameter("ids", ids, f"{n} ids")
    first = sampler.free(n) if start is None else np.asarray(start, float).reshape(n, 2)
    if start is not None and not world.contains(first).all():
        raise SightlinkError("a start position of random_waypoint is not in free space")
    out = []
    for k in range(n):
        p, t = first[k], 0.0
        pts: list[list[float]] = []
        _walk(pts, p, 0.0)
        while t < duration:
            dest = sampler.seen_from(p)
            if dest is None:  # nowhere to go from here: stay
                t = duration
                _walk(pts, p, t)
                break
            t += float(np.hypot(*(dest - p))) / rng.uniform(min_speed, max_speed)
            _walk(pts, dest, t)
            p = dest
            pause = rng.uniform(0.0, max_pause)
            if pause > 0:
                t += pause
                _walk(pts, p, t)
        out.append(Movement(ids[k], np.asarray(pts, float)))
    return tuple(out)


def nomadic(world: World, groups: Sequence[int], duration: float, *, min_speed: float = 0.5,
            max_speed: float = 1.5, max_pause: float = 20.0, max_dist: float = 10.0, seed: int = 0,
            ids: Sequence[int] | None = None) -> tuple[Movement, ...]:
    """Groups of `groups[g]` units around reference points moving by random waypoint.

    Units are numbered group after group (or take `ids` in that order). See the module
    docstring for the rules that keep members in free space.
    """
    _check(min_speed, max_speed, max_pause, duration)
    if not (math.isfinite(max_dist) and max_dist > 0):
        raise BadParameter("max_dist", max_dist, "a finite number > 0")
    if not groups or any(int(g) < 1 for g in groups):
        raise BadParameter("groups", list(groups), "one or more group sizes >= 1")
    rng = np.random.default_rng(seed)
    sampler = _Sampler(world, rng)
    total = int(sum(groups))
    ids = list(range(total)) if ids is None else [int(i) for i in ids]
    if len(ids) != total:
        raise BadParameter("ids", ids, f"{total} ids")
    out: list[Movement] = []
    taken = 0
    for size in groups:
        ref = sampler.free(1)[0]
        members = []
        for _ in range(int(size)):
            m = sampler.seen_from(ref, centre=ref, radius=max_dist)
            members.append(ref.copy() if m is None else m)
        tracks: list[list[list[float]]] = [[[0.0, float(m[0]), float(m[1])]] for m in members]
        here = [m.copy() for m in members]
        t = 0.0
        while t < duration:
            # the reference point pauses: members roam near it, among points it sees
            pause_end = t + rng.uniform(0.0, max_pause)
            for k in range(len(here)):
                tk = t
                while tk < pause_end:
                    dest = sampler.seen_from(ref, also=here[k], centre=ref, radius=max_dist)
                    if dest is None:
                        break
                    arrive = tk + float(np.hypot(*(dest - here[k]))) / rng.uniform(min_speed, max_speed)
                    if arrive > pause_end:
                        break  # the leg would outlast the pause: wait for the group
                    _walk(tracks[k], dest, arrive)
                    here[k], tk = dest, arrive
                    rest = min(rng.uniform(0.0, max_pause), pause_end - tk)
                    if rest > 0:
                        tk += rest
                        _walk(tracks[k], here[k], tk)
                if tk < pause_end:
                    _walk(tracks[k], here[k], pause_end)
            t = pause_end
            if t >= duration:
                break
            # the reference point walks: members come along
            dest = sampler.seen_from(ref, min_dist=max_dist)
            if dest is None:
                t = duration
                for k in range(len(here)):
                    _walk(tracks[k], here[k], t)
                break
            arrive = t + float(np.hypot(*(dest - ref))) / rng.uniform(min_speed, max_speed)
            moved = [h + (dest - ref) for h in here]
            shifted = np.array(moved)
            ok = world.contains(shifted) & visible_pairs(world, np.array(here), shifted) & \
                visible_pairs(world, np.repeat(dest[None], len(here), 0), shifted)
            for k in range(len(here)):
                if ok[k]:
                    _walk(tracks[k], moved[k], arrive)
                    here[k] = moved[k]
                else:
                    # to the reference point, along its leg, onto its destination
                    a, b = float(np.hypot(*(ref - here[k]))), float(np.hypot(*(dest - ref)))
                    _walk(tracks[k], ref, t + (arrive - t) * a / (a + b))
                    _walk(tracks[k], dest, arrive)
                    here[k] = dest.copy()
            ref, t = dest, arrive
        for k, track in enumerate(tracks):
            out.append(Movement(ids[taken + k], np.asarray(track, float)))
        taken += int(size)
    return tuple(out)


def positions_at(movements: Sequence[Movement], t: float) -> np.ndarray:
    """(n, 2) positions of the units at time t."""
    return np.array([m.position(t) for m in movements]).reshape(-1, 2)


# ------------------------------------------------------------------ BonnMotion files


def format_movements(movements: Iterable[Movement]) -> str:
    """BonnMotion `.movements` text (2-D): one line per unit, in order, "t x y t x y ..."."""
    return "".join(" ".join(repr(float(v)) for v in m.waypoints.ravel()) + "\n" for m in movements)


def parse_movements(text: str, source: str = "movements", dims: int | None = None) -> tuple[Movement, ...]:
    """Units of a `.movements` text, numbered 0, 1, ... by line; SightlinkError names a bad line.

    The number of coordinates per waypoint is read, as BonnMotion reads it: a first line
    ``#3D`` (which BonnMotion writes for 3-D output) means (t, x, y, z), otherwise `dims`
    (from the scenario's ``.params``, see :func:`read_movements`), otherwise (t, x, y).
    Other lines starting with ``#`` are comments. A z coordinate is read and dropped: units
    walk on the world's plane.
    """
    return _parse(text, source, dims)[0]


def _parse(text: str, source: str, dims: int | None) -> tuple[tuple[Movement, ...], list[int]]:
    lines = text.splitlines()
    first = next((ln.strip() for ln in lines if ln.strip()), "")
    marked = first.upper() == "#3D"
    if marked and dims == 2:
        raise SightlinkError(f"{source}: the file says #3D but its .params says J=2D")
    dims = 3 if marked else (dims or 2)
    width = dims + 1
    names = "(t, x, y, z)" if dims == 3 else "(t, x, y)"
    out, where_of = [], []
    for i, line in enumerate(lines):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        where = f"{source} line {i + 1}"
        try:
            values = np.array([float(f) for f in fields])
        except ValueError:
            raise SightlinkError(f"{where}: not a list of numbers") from None
        if len(values) % width:
            hint = " (a 3-D file starts with a line #3D, or has J=3D in its .params)" \
                if dims == 2 and len(values) % 4 == 0 else ""
            raise SightlinkError(f"{where}: {len(values)} numbers, expected {names} waypoints{hint}")
        if not np.isfinite(values).all():
            raise SightlinkError(f"{where}: a number is not finite")
        w = values.reshape(-1, width)[:, :3]
        if (np.diff(w[:, 0]) < 0).any():
            raise SightlinkError(f"{where}: times go backwards")
        out.append(Movement(len(out), np.ascontiguousarray(w)))
        where_of.append(i + 1)
    return tuple(out), where_of


def _obstacle_name(world: World, k: int) -> str:
    props = world.obstacle_properties[k] if k < len(world.obstacle_properties) else {}
    return str(props.get("name", f"obstacle {k}"))


def _segment_block(world: World, a: np.ndarray, b: np.ndarray) -> tuple[str, float] | None:
    """The first obstacle (its name) whose interior the segment a→b enters, and how far along
    (0..1); ("the boundary", f) where it leaves the world; None if it stays in free space."""
    line = shapely.LineString([a, b])
    length = line.length
    best: tuple[str, float] | None = None
    for k, ob in enumerate(world.obstacles):
        if not line.intersects(ob) or not line.relate_pattern(ob, "T********"):
            continue  # touching a vertex or running along an edge is allowed
        cut = line.intersection(ob)
        f = min(line.project(shapely.Point(c)) for g in getattr(cut, "geoms", [cut])
                for c in g.coords) / length
        if best is None or f < best[1]:
            best = (f"obstacle '{_obstacle_name(world, k)}'", f)
    if best is None and not world.boundary.covers(line):
        out = line.difference(world.boundary)
        f = min(line.project(shapely.Point(c)) for g in getattr(out, "geoms", [out]) for c in g.coords) / length
        best = ("the boundary", f)
    return best


def check_movements(world: World, movements: Sequence[Movement], source: str = "movements",
                    lines: Sequence[int] | None = None) -> None:
    """Refuse motion that leaves free space: every waypoint in E and every walk a segment in E.

    Raises SightlinkError naming the unit (and its line in `source`), the time, and the
    obstacle entered (or the boundary left). Walks are checked together with one vectorised
    line-of-sight test (`visible_pairs`), so a unit that walks through a building between two
    free waypoints is caught; only a refused walk is looked at again to name the obstacle.
    """
    def who(k: int) -> str:
        m = movements[k]
        return f"{source}: unit {m.node}" + (f" (line {lines[k]})" if lines is not None else "")

    for k, m in enumerate(movements):
        w = m.waypoints
        ok = world.contains(w[:, 1:])
        if not ok.all():
            j = int(np.flatnonzero(~ok)[0])
            ob = int(world.obstacle_index(w[j:j + 1, 1:])[0])
            what = f"inside obstacle '{_obstacle_name(world, ob)}'" if ob >= 0 else "outside the boundary"
            raise SightlinkError(f"{who(k)} is {what} at t = {w[j, 0]:g} s "
                                 f"(x = {w[j, 1]:g}, y = {w[j, 2]:g}) in world '{world.name}'")
    legs = [(k, j) for k, m in enumerate(movements) for j in range(len(m.waypoints) - 1)
            if (m.waypoints[j, 1:] != m.waypoints[j + 1, 1:]).any()]
    if not legs:
        return
    a = np.array([movements[k].waypoints[j, 1:] for k, j in legs])
    b = np.array([movements[k].waypoints[j + 1, 1:] for k, j in legs])
    seen = visible_pairs(world, a, b)
    for i in np.flatnonzero(~seen):
        k, j = legs[int(i)]
        w = movements[k].waypoints
        block = _segment_block(world, w[j, 1:], w[j + 1, 1:])
        if block is None:  # within the visibility test's tolerance of an edge: not a crossing
            continue
        what, f = block
        t = w[j, 0] + f * (w[j + 1, 0] - w[j, 0])
        verb = "leaves" if what == "the boundary" else "walks into"
        raise SightlinkError(f"{who(k)} {verb} {what} at t = {t:.6g} s on its walk from "
                             f"({w[j, 1]:g}, {w[j, 2]:g}) at t = {w[j, 0]:g} s to ({w[j + 1, 1]:g}, "
                             f"{w[j + 1, 2]:g}) at t = {w[j + 1, 0]:g} s, in world '{world.name}'")


#: largest `.movements` file read, and its largest unpacked size when gzipped
MAX_MOVEMENTS_BYTES = 64 << 20


def _params_dims(path: str, source: str) -> int | None:
    """Coordinates per waypoint from a BonnMotion `.params` beside the movements: J=3D / J=2D,
    or (older files without J) 3 when a depth z is given; None without a `.params` file."""
    if not os.path.exists(path):
        return None
    keys = {}
    for line in read_text(path, what="BonnMotion parameters", max_bytes=1 << 20).splitlines():
        key, sep, value = line.partition("=")
        if sep:
            keys[key.strip()] = value.strip()
    j = keys.get("J", "").upper()
    if j in ("2D", "3D"):
        return int(j[0])
    if j:
        raise SightlinkError(f"{path}: J={keys['J']}, expected 2D or 3D")
    return 3 if "z" in keys else 2


def movements_base(path: str | os.PathLike) -> str | None:
    """The scenario's base name of a BonnMotion `NAME.movements` or `NAME.movements.gz`, else None."""
    name = os.fspath(path)
    for suffix in (".movements.gz", ".movements"):
        if name.endswith(suffix) and len(name) > len(suffix):
            return name[: -len(suffix)]
    return None


def write_movements(path: str | os.PathLike, movements: Iterable[Movement]) -> None:
    """Write `.movements` text, gzipped (as BonnMotion writes it) when `path` ends in `.gz`."""
    text = format_movements(movements)
    if os.fspath(path).endswith(".gz"):
        with gzip.open(path, "wt", encoding="utf-8") as f:
            f.write(text)
    else:
        with open(path, "w") as f:
            f.write(text)


def read_movements(path: str | os.PathLike, world: World | None = None) -> tuple[Movement, ...]:
    """Units of a BonnMotion scenario: `NAME.movements.gz` (as BonnMotion writes it) or plain
    `NAME.movements`, with 2-D or 3-D waypoints read from the file's ``#3D`` line or from
    `NAME.params` (J=); if `world` is given, every waypoint and walk is checked against it
    (:func:`check_movements`). Files are read through `planning.inputs`: regular files only,
    at most `MAX_MOVEMENTS_BYTES` on disk and unpacked.
    """
    name = os.fspath(path)
    base = movements_base(name)
    if base is None:
        raise SightlinkError(f"{name}: a BonnMotion file is named NAME.movements.gz or NAME.movements")
    if name.endswith(".gz"):
        text = read_gzip_text(name, what="movements", max_bytes=MAX_MOVEMENTS_BYTES,
                              max_inflated=MAX_MOVEMENTS_BYTES)
    else:
        text = read_text(name, what="movements", max_bytes=MAX_MOVEMENTS_BYTES)
    movements, lines = _parse(text, name, _params_dims(base + ".params", name))
    if world is not None:
        check_movements(world, movements, name, lines)
    return movements


# ------------------------------------------------------------------ traces


def trace_rows(movements: Sequence[Movement], duration: float, kind: str = "unit",
               step: float = TRACE_STEP_S) -> list[tuple[float, str, int, float, float]]:
    """(t, kind, id, x, y) rows at t = 0, step, 2·step, ... <= duration, time-major."""
    if not (math.isfinite(step) and step > 0):
        raise BadParameter("step", step, "a finite number > 0")
    times = np.arange(0.0, duration + 1e-9, step)
    pos = [m.position(times) for m in movements]
    return [(float(t), kind, m.node, float(pos[k][i, 0]), float(pos[k][i, 1]))
            for i, t in enumerate(times) for k, m in enumerate(movements)]


def write_trace(file: str | os.PathLike | io.TextIOBase, rows: Iterable[tuple[float, str, int, float, float]]) -> None:
    """CSV `t,kind,id,x,y` (t to the millisecond, positions to the millimetre)."""
    def emit(f) -> None:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["t", "kind", "id", "x", "y"])
        for t, kind, node, x, y in rows:
            w.writerow([f"{t:.3f}", kind, node, f"{x:.3f}", f"{y:.3f}"])

    if isinstance(file, io.TextIOBase):
        emit(file)
    else:
        with open(file, "w", newline="") as f:
            emit(f)
