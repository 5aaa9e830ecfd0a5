"""Motion planning for car-like vehicles (dissertation ch. 5), split as OMPL splits it.

- :mod:`~planning.motion.statespace`: point, Dubins and Reeds-Shepp steering (exact shortest paths);
- :mod:`~planning.motion.validity`: whole-motion validity against a World for a vehicle radius;
- :mod:`~planning.motion.objectives`: scalar and vector cost objectives (eq. 5.1-5.11);
- :mod:`~planning.motion.rrtstar`: RRT* with goal regions, rewiring and shortcutting (Alg. 11-13);
- :mod:`~planning.motion.multiobjective`: missions: observed units, adversaries (Alg. 14),
  cooperating vehicles (Alg. 15), the scalarised baselines, and the Pareto front of paths.
"""

from planning.motion.multiobjective import (
    MAX_ITERATIONS,
    METHODS,
    Adversary,
    PathPlan,
    PathReport,
    make_objective,
    plan_adversarial,
    plan_cooperative,
    plan_path,
    planned_paths,
    report_path,
)
from planning.motion.objectives import (Clearance, Exposure, Length, Objective, ParetoObjective, PathLength,
                                        TchebycheffObjective, Time, Visibility, WeightedObjective)
from planning.motion.rrtstar import GoalRegion, RRTStar, Solution, shortcut
from planning.motion.statespace import DubinsSpace, PointSpace, ReedsSheppSpace, StateSpace, Steering, make_space
from planning.motion.validity import ValidityChecker

__all__ = [
    "MAX_ITERATIONS", "METHODS", "Adversary", "PathPlan", "PathReport", "make_objective", "plan_adversarial",
    "plan_cooperative", "plan_path", "planned_paths", "report_path", "Clearance", "Exposure", "Length", "Objective", "ParetoObjective", "WeightedObjective", "TchebycheffObjective", "PathLength", "Time",
    "Visibility", "GoalRegion", "RRTStar", "Solution", "shortcut", "DubinsSpace", "PointSpace",
    "ReedsSheppSpace", "StateSpace", "Steering", "make_space", "ValidityChecker",
]
