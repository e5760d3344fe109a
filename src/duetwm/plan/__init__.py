"""Latent planning: the normalised goal cost, CEM / MPPI, the MPC controller, an analytic test model.

Public API::

    PlanConfig, plan_preset(name, **overrides), PLAN_PRESETS          # plan/config.py
    CEMPlanner(cfg).plan(model, z, state, goal, generator, init_mean) -> PlanResult
    MPPIPlanner(cfg), build_planner(cfg), shift_plan(actions, executed)  # plan/cem.py
    PlanningCost(model, z, state, goal, horizon)(actions) -> (J [B], per-view raw costs)  # plan/costs.py
    run_episode(env, policy, seed, ...), PlannerPolicy, ZeroPolicy, RandomPolicy, CallablePolicy  # plan/mpc.py
    AnalyticWorldModel(views, num_patches, dim, seed)                 # plan/analytic.py
"""

from duetwm.plan.analytic import AnalyticWorldModel
from duetwm.plan.cem import CEMPlanner, MPPIPlanner, PlanResult, build_planner, shift_plan
from duetwm.plan.config import PLAN_PRESETS, PlanConfig, plan_preset
from duetwm.plan.costs import PlanningCost

__all__ = ["AnalyticWorldModel", "CEMPlanner", "MPPIPlanner", "PlanResult", "build_planner", "shift_plan",
           "PLAN_PRESETS", "PlanConfig", "plan_preset", "PlanningCost"]
