"""Motion planning (paper III-B): graph-map global path (Algorithms 1-2), local trajectory
(A*, RRT through viewpoints, CHOMP, B-spline, speed profile) and a greedy A* baseline."""

from phenocli.planning.occupancy import PlanningGrid, RobotParams
from phenocli.planning.planner import PlanParams, Route, check_inputs, plan_baseline, plan_route

__all__ = ["PlanParams", "PlanningGrid", "RobotParams", "Route", "check_inputs", "plan_baseline", "plan_route"]
