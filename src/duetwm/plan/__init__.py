"""Latent planning: the normalised goal cost, CEM / MPPI, the MPC controller, an analytic test model.

See ``docs/planning.md``. Public API::

    PlanConfig, plan_preset(name, **overrides), PLAN_PRESETS          # plan/config.py
    CEMPlanner(cfg).plan(model, z, state, goal, generator, init_mean) -> PlanResult
    MPPIPlanner(cfg), build_planner(cfg), shift_plan(actions, executed)  # plan/cem.py
    PlanningCost(model, z, state, goal, horizon)(actions) -> (J [B], per-view raw costs)  # plan/costs.py
    run_episode(env, policy, seed, ...), PlannerPolicy, ZeroPolicy, RandomPolicy, CallablePolicy  # plan/mpc.py
    AnalyticWorldModel(views, num_patches, dim, seed)                 # plan/analytic.py

Torch-backed names are imported lazily, so the config loader (which imports ``duetwm.plan.config``)
stays light.
"""

from duetwm._lazy import lazy_exports
from duetwm.plan.config import PLAN_PRESETS, PlanConfig, plan_preset

_LAZY = {
    "AnalyticWorldModel": "duetwm.plan.analytic",
    "CEMPlanner": "duetwm.plan.cem",
    "MPPIPlanner": "duetwm.plan.cem",
    "PlanResult": "duetwm.plan.cem",
    "build_planner": "duetwm.plan.cem",
    "shift_plan": "duetwm.plan.cem",
    "PlanningCost": "duetwm.plan.costs",
    "run_episode": "duetwm.plan.mpc",
    "PlannerPolicy": "duetwm.plan.mpc",
    "ZeroPolicy": "duetwm.plan.mpc",
    "RandomPolicy": "duetwm.plan.mpc",
    "CallablePolicy": "duetwm.plan.mpc",
}

__all__ = ["PLAN_PRESETS", "PlanConfig", "plan_preset", *_LAZY]


__getattr__ = lazy_exports(__name__, _LAZY)
