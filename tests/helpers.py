"""Random worlds, independent references and process helpers for the tests.

The references here use shapely's exact predicates one segment at a time: slow, simple and
independent of sightlink's vectorised kernel. The process helpers start and stop the real
processes (Zenoh peers, daemons) that end-to-end tests run on loopback.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import shapely
from hypothesis import strategies as st
from shapely.geometry import LineString, Polygon

from planning.world import World
from sim.processes import free_port, free_ports  # noqa: F401  (the tests' processes take ports the same way)


def random_world(seed: int, n_obstacles: int = 6, size: float = 100.0, grid: bool = False) -> World:
    """A square world with random non-overlapping obstacles.

    `grid=True` snaps every vertex to whole metres and uses axis-aligned and 45° shapes, so
    that collinear vertices, grazing lines and shared directions are common.
    """
    rng = np.random.default_rng(seed)
    placed: list[Polygon] = []
    tries = 0
    while len(placed) < n_obstacles and tries < 500:
        tries += 1
        if grid:
            x, y = rng.integers(5, int(size) - 15, size=2).astype(float)
            w, h = rng.integers(2, 12, size=2).astype(float)
            kind = rng.integers(0, 3)
            if kind == 0:
                poly = shapely.box(x, y, x + w, y + h)
            elif kind == 1:  # L-shape: a reflex vertex
                poly = Polygon([(x, y), (x + w, y), (x + w, y + 2), (x + 2, y + 2), (x + 2, y + h), (x, y + h)])
            else:  # 45-degree diamond with a collinear extra vertex
                poly = Polygon([(x + 3, y), (x + 6, y + 3), (x + 3, y + 6), (x, y + 3), (x + 1.5, y + 1.5)])
        else:
            c = rng.uniform(8, size - 8, size=2)
            n = int(rng.integers(3, 8))
            ang = np.sort(rng.uniform(0, 2 * np.pi, n))
            rad = rng.uniform(2, 9, n)
            poly = Polygon(np.column_stack([c[0] + rad * np.cos(ang), c[1] + rad * np.sin(ang)]))
        if not poly.is_valid or poly.area < 1:
            continue
        if not shapely.box(0, 0, size, size).contains(poly):
            continue
        if any(poly.intersects(p) for p in placed):
            continue
        placed.append(poly)
    return World.from_polygons(shapely.box(0, 0, size, size), placed, name=f"random-{seed}")


def free_points(world: World, n: int, rng: np.random.Generator, grid: bool = False) -> np.ndarray:
    x0, y0, x1, y1 = world.bounds
    out = []
    while sum(len(o) for o in out) < n:
        if grid:
            pts = rng.integers(int(x0), int(x1) + 1, size=(4 * n, 2)).astype(float)
        else:
            pts = rng.uniform([x0, y0], [x1, y1], size=(4 * n, 2))
        out.append(pts[world.contains(pts)])
    return np.concatenate(out)[:n]


def ref_visible(world: World, p, q, sight_range: float | None = None) -> bool:
    """DESIGN.md's definition, literally: the closed segment lies in closed free space."""
    p, q = np.asarray(p, float), np.asarray(q, float)
    if sight_range is not None and np.hypot(*(q - p)) > sight_range:
        return False
    if np.allclose(p, q):
        return bool(world.free_space.covers(shapely.Point(p)))
    return bool(world.free_space.covers(LineString([p, q])))


def ref_blocked_length(world: World, a, b) -> float:
    line = LineString([a, b])
    total = 0.0
    for ob in world.obstacles:
        inside = line.intersection(ob).length
        along = line.intersection(ob.boundary).length
        total += inside - along
    return total


seeds = st.integers(min_value=0, max_value=2**31 - 1)

#: the repository root, the working directory and PYTHONPATH of the processes tests start
ROOT = Path(__file__).resolve().parent.parent


# ------------------------------------------------------------------ processes on loopback

async def connected(*transports, timeout: float = 5.0) -> bool:
    """Wait until every transport has a peer (Zenoh sessions find each other in ~0.1 s)."""
    import asyncio
    import time

    end = time.monotonic() + timeout
    while not all(t.connected() for t in transports):
        if time.monotonic() > end:
            return False
        await asyncio.sleep(0.05)
    return True


def start_module(module: str, *args: str, env: dict | None = None, **kw) -> subprocess.Popen:
    """`python -m module args...` from the repository root with this checkout on PYTHONPATH;
    stdout discarded and stderr kept (text) unless `kw` says otherwise."""
    kw = {"stdout": subprocess.DEVNULL, "stderr": subprocess.PIPE, "text": True, **kw}
    return subprocess.Popen([sys.executable, "-m", module, *args], cwd=ROOT,
                            env=dict(os.environ, PYTHONPATH=str(ROOT), **(env or {})), **kw)


def stop_processes(procs, timeout: float = 10.0) -> list[str]:
    """SIGTERM every process still running, then wait for each (SIGKILL after `timeout` s);
    the stderr each left, "" where it was not piped or had to be killed."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    errs = []
    for p in procs:
        try:
            _, err = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.communicate()
            err = ""
        errs.append(err or "")
    return errs


def run_cli(*args: str, prog: str = "groundstation.cli", timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    """Run a sightlink CLI in a subprocess, as a user would."""
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run([sys.executable, "-m", prog, *args], capture_output=True, text=True,
                          timeout=timeout, env=env, **kw)


_MAINS = {"groundstation.cli": "groundstation.cli", "sim.cli": "sim.cli", "rover.daemon": "rover.daemon"}


def run_main(*args: str, prog: str = "groundstation.cli") -> subprocess.CompletedProcess:
    """Run a sightlink CLI in this process through its `main(argv)`, capturing its output.

    Returns what `run_cli` returns (exit status, stdout, stderr), so the same assertions
    serve both; argparse's exits count as exit statuses. Much faster than a new interpreter.
    """
    import contextlib
    import importlib
    import io
    import warnings

    module = importlib.import_module(_MAINS.get(prog, prog))
    entry = getattr(module, "main", None) or getattr(module, "cli")
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), \
            warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")
        try:
            code = entry(list(args))
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    extra = "".join(f"{w.filename}:{w.lineno}: {w.category.__name__}: {w.message}\n" for w in caught
                    if not issubclass(w.category, (DeprecationWarning, PendingDeprecationWarning)))
    return subprocess.CompletedProcess([prog, *args], int(code or 0), out.getvalue(), err.getvalue() + extra)


def assert_user_error(proc: subprocess.CompletedProcess, *needles: str) -> None:
    """Exit status 2, one line on stderr naming the problem, no traceback."""
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    err = proc.stderr.strip()
    assert "Traceback" not in err, err
    assert len(err.splitlines()) == 1, err
    for n in needles:
        assert n.lower() in err.lower(), (n, err)


def write_json(path, obj) -> str:
    with open(path, "w") as f:
        json.dump(obj, f)
    return str(path)
