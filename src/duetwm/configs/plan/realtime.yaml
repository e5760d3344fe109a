# The serving default (`duet serve --plan realtime`): the search size only (samples, top-k, iterations),
# laid over the checkpoint's own plan config. The cheapest setting of the planner search on the CPU
# study's DUET (docs/performance.md, "Fewer rollouts for the same success") whose success rate lies in the
# interval of the paper's search (N=800, top-50, I=2) on reach and angled reach and whose mean final
# position error on reach is within 1 cm of it: 130 rollouts per planning step instead of 1602.
# `duet eval --plan realtime` starts from the PlanConfig defaults, as every preset there does; to evaluate
# it over a checkpoint's own settings, use `duet eval --samples 64 --topk 8 --iterations 2`.
samples: 64
topk: 8
iterations: 2
