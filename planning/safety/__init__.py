"""Construction safety planning (dissertation ch. 4): plans of an activity graph simulated with
moving equipment and workers, scored for struck-by risk, and the Pareto-best plan chosen.

- :mod:`~planning.safety.scenario`: the site, obstacles over time, activities, equipment, workers;
- :mod:`~planning.safety.plans`: topological orders (lazy, counted) and Algorithm 7's queues;
- :mod:`~planning.safety.paths`: truck paths (Reeds-Shepp via ``planning.motion``), crane hook
  arcs, the workers' Voronoi roadmap (Algorithm 9);
- :mod:`~planning.safety.coordination`: A* in the coordination space (§4.8) and worker
  velocity tuning (Algorithm 10);
- :mod:`~planning.safety.simulate`: event scheduling models (eq. 4.3-4.5) and Algorithm 8 on SimPy;
- :mod:`~planning.safety.scores`: risk (eq. 4.7-4.11), cost and the plan choice (eq. 4.12-4.16);
- :mod:`~planning.safety.run`: many plans and variants in any executor.

Pure: no files, clocks or threads (SimPy is an in-process discrete-event engine).
"""

from planning.safety.plans import ActivityGraph, Plan, activity_queues, count_orders, make_plans, topological_orders
from planning.safety.run import VARIANTS, choose, evaluate, run_plans, variants_of
from planning.safety.scenario import Scenario, parse_scenario
from planning.safety.scores import Choice, Figures, choose_plan, speed_risk
from planning.safety.simulate import PlanResult, SimulationError, check_scenario, simulate_plan

__all__ = [
    "ActivityGraph", "Plan", "activity_queues", "count_orders", "make_plans", "topological_orders", "VARIANTS",
    "choose", "evaluate", "run_plans", "variants_of", "Scenario", "parse_scenario", "Choice", "Figures",
    "choose_plan", "speed_risk", "PlanResult", "SimulationError", "check_scenario", "simulate_plan",
]

#: the scenarios shipped with the package (planning/safety/data/NAME.toml)
BUILTIN_SCENARIOS = ("two_buildings", "depot")
