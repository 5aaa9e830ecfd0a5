"""Where units will be: dead reckoning in free space, and when a unit will leave every vehicle's sight.

Problem: a repair takes time (an auction, then a drive), and a unit walks on meanwhile. A goal
region built for where the unit is now is, on arrival, a region for where it was; and a unit
walking towards the edge of its server's visibility region will be out of sight before any
repair that waits for it to go could arrive. Both need the unit's position a few seconds
ahead.

Method. A unit's position at time t ahead is its position now plus t times its velocity (as
its beacons give it), stopped where the straight walk would leave free space (a unit does not
walk through walls; it stops or turns there, and stopping is the estimate that overshoots
least). `exit_time` samples that walk every `step` seconds up to a horizon and returns the
first sample that no vehicle sees (line of sight within the range, `planning.visibility`):
the predicted time the unit leaves sight, exact up to the step.

This is beyond the dissertation's Algorithm 5, which reacts to a unit already lost (§3.6).

Complexity: `walk` is O(k) point-in-polygon tests for k times; `exit_time` one vectorised
line-of-sight call for (n vehicles × k samples).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from planning.errors import BadParameter
from planning.visibility import visible_pairs
from planning.world import World

__all__ = ["walk", "exit_time"]


def walk(world: World, position, velocity, times: Sequence[float] | np.ndarray) -> np.ndarray:
    """(k, 2) dead-reckoned positions of a unit at `times` (seconds ahead, >= 0).

    The walk from `position` along `velocity` (m/s) stops at its last sample in free space
    (samples 0.25 m apart, or finer for short walks): a unit is not predicted through an obstacle.
    A `position` outside free space, or a velocity that is not finite, predicts no motion.
    """
    p = np.asarray(position, float).reshape(2)
    v = np.asarray(velocity, float).reshape(2)
    t = np.asarray(times, float).reshape(-1)
    if not np.isfinite(t).all() or (t < 0).any():
        raise BadParameter("times", t, "finite times >= 0")
    if not len(t):
        return np.zeros((0, 2))
    if not (np.isfinite(v).all() and np.isfinite(p).all()) or not world.contains(p[None])[0]:
        return np.repeat(p[None], len(t), axis=0)
    speed = float(np.hypot(*v))
    far = float(t.max()) * speed
    if far <= 0:
        return np.repeat(p[None], len(t), axis=0)
    # the free part of the straight walk, sampled: its first sample outside free space ends it
    s = np.linspace(0.0, far, max(2, int(math.ceil(far / 0.25)) + 1))
    line = p + np.outer(s / speed, v)
    free = world.contains(line) | (s == 0)
    reach = s[-1] if free.all() else s[max(0, int(np.argmin(free)) - 1)]
    d = np.minimum(t * speed, reach)
    return p + np.outer(d / speed, v)


def exit_time(world: World, vehicles, position, velocity, *, horizon: float, step: float = 0.5,
              sight_range: float | None = None) -> float:
    """Seconds until the unit at `position`, walking at `velocity`, is seen by none of `vehicles`
    ((n, 2) positions that stay where they are): 0 when no vehicle sees it now, `math.inf` when
    it stays in sight up to `horizon`. Exact up to `step` (the first unseen sample is returned).
    """
    if not (math.isfinite(horizon) and horizon >= 0):
        raise BadParameter("horizon", horizon, "a finite number >= 0")
    if not (math.isfinite(step) and step > 0):
        raise BadParameter("step", step, "a finite number > 0")
    q = np.asarray(vehicles, float).reshape(-1, 2)
    t = np.arange(0.0, horizon + 1e-9, step)
    if not len(q):
        return 0.0
    path = walk(world, position, velocity, t)
    a = np.repeat(q, len(t), axis=0)
    b = np.tile(path, (len(q), 1))
    seen = visible_pairs(world, a, b, sight_range=sight_range).reshape(len(q), len(t)).any(axis=0)
    if seen.all():
        return math.inf
    return float(t[int(np.argmin(seen))])
