"""`sightlink-sim mission`: the whole fleet as separate processes on loopback, measured.

The rooms: `spec` (what a mission is, the daemons' rates), `plan` (the units' motion and the
rovers' valid start), `run` (the processes, what is watched, the CLI), `watch` (decoding and
recording every publication), `truth` (the pure arithmetic of ground truth, verdicts and
episodes), `outcomes` (the mission judged: disconnection episodes, repairs that restored sight,
the bound), `report` (the figures, the two verdicts and the table), `draw` (the picture and the
trace file), `campaign` (many missions in parallel, the policies side by side). The names most
callers need are re-exported here.
"""

from sim.mission.draw import draw, write_trace
from sim.mission.plan import Plan, initial_placement, plan_mission, unit_motion
from sim.mission.report import MissionReport, table
from sim.mission.run import Hook, MissionRun, register, run_mission
from sim.mission.spec import DEFAULT, FIRST_UNIT, FLEET, STATION_ID, MissionSpec, daemon_rates
from sim.mission.watch import Monitor, Records

__all__ = ["DEFAULT", "FIRST_UNIT", "FLEET", "STATION_ID", "Hook", "MissionReport", "MissionRun", "MissionSpec",
           "Monitor", "Plan", "Records", "daemon_rates", "draw", "initial_placement", "plan_mission", "register",
           "run_mission", "table", "unit_motion", "write_trace"]
