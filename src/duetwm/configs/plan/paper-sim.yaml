# The paper's simulation planner: the PlanConfig defaults (N=800 samples, top-k 50, 2 iterations, H=1).
{}
