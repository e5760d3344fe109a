"""Latent planning: the normalised goal cost, CEM / MPPI, the MPC controller, an analytic test model.

See ``docs/planning.md``. Public API::

    PlanConfig                                                        # plan/config.py (no torch)
    (presets: duetwm.config.plan_preset(name, **overrides), plan_presets(); YAML in configs/plan/)
    CEMPlanner(cfg).plan(model, z, state, goal, generator, init_mean) -> PlanResult; shift_plan  # plan/cem.py
    PlanningCost(model, z, state, goal, horizon)(actions) -> (J [B], per-view raw costs)  # plan/costs.py
    run_episode(env, policy, seed, ...), control_loop, PlannerPolicy, ZeroPolicy, RandomPolicy, CallablePolicy  # plan/mpc.py
    RecordVideo(env, path), ProgressBar(env, total)                   # plan/recording.py
    AnalyticWorldModel(views, num_patches, dim, seed)                 # plan/analytic.py
"""
