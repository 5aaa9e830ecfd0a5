"""The case studies of §5.11 of the dissertation, as data on the built-in ``field`` world.

The dissertation's figures give the layout (a central obstacle, units beside it, start and
goal regions on either side) but not coordinates; these scenarios rebuild that layout on
the ``field`` world (100 m x 100 m, one central obstacle). Used by the examples in
``examples/motion_*.py`` and by ``benchmarks/table51.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planning.motion.multiobjective import Adversary
from planning.motion.rrtstar import GoalRegion

__all__ = ["Vehicle", "Scenario", "CASE1", "CASE2", "CASE3", "CASE4"]


@dataclass(frozen=True)
class Vehicle:
    start: np.ndarray  # (x, y, heading in radians)
    goal: GoalRegion
    units: np.ndarray  # (U, 2) units this vehicle observes


@dataclass(frozen=True)
class Scenario:
    name: str
    world: str
    vehicles: tuple[Vehicle, ...]
    sight_range: float
    turning_radius: float = 3.0
    adversaries: tuple[Adversary, ...] = ()


#: Case study 1 (Fig. 5.2): one vehicle, one unit behind the central obstacle.
CASE1 = Scenario("single unit", "field",
                 (Vehicle(np.array([10.0, 10.0, 0.0]), GoalRegion.point(90.0, 10.0, 4.0), np.array([[50.0, 85.0]])),),
                 sight_range=50.0)

_UNITS2 = np.array([[20.0, 78.0], [82.0, 20.0]])
#: Case study 2 (Fig. 5.3, Table 5.1): two vehicles, both observing two units.
CASE2 = Scenario("two vehicles, two units", "field",
                 (Vehicle(np.array([5.0, 40.0, 0.0]), GoalRegion.point(95.0, 62.0, 4.0), _UNITS2),
                  Vehicle(np.array([45.0, 5.0, np.pi / 2]), GoalRegion.point(58.0, 95.0, 4.0), _UNITS2)),
                 sight_range=40.0)

#: Case study 3 (Fig. 5.4): one vehicle, two units, two adversaries (Algorithm 14).
CASE3 = Scenario("adversaries", "field",
                 (Vehicle(np.array([50.0, 4.0, np.pi / 2]), GoalRegion.point(50.0, 95.0, 4.0),
                          np.array([[15.0, 50.0], [85.0, 70.0]])),),
                 sight_range=40.0,
                 adversaries=(Adversary(20.0, 20.0, 5.0, 12.0), Adversary(85.0, 45.0, 5.0, 12.0)))

#: Case study 4 (Fig. 5.5): two cooperating vehicles, each observing its own unit (Algorithm 15).
CASE4 = Scenario("cooperation", "field",
                 (Vehicle(np.array([5.0, 20.0, 0.0]), GoalRegion.point(95.0, 30.0, 4.0), np.array([[30.0, 5.0]])),
                  Vehicle(np.array([5.0, 80.0, 0.0]), GoalRegion.point(95.0, 80.0, 4.0), np.array([[40.0, 95.0]]))),
                 sight_range=45.0)
