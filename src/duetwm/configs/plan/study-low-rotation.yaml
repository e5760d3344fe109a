# The CPU study's search with half its rotation std (0.05 rad per step instead of 0.1): the planner
# ablation of docs/results.md ("Planner search"). Under the paper's rule it helps reach (less early
# orientation drift) and breaks angled reach (45 deg turns no longer fit in 40 steps); with
# plan.select=best and plan.normalization=per_view it costs angled reach less (docs/results.md, "Half the
# rotation noise under the two options"). Not the study's setting.
samples: 64
topk: 8
iterations: 2
horizon: 1
temperature: 0.1
init_std: [0.03, 0.03, 0.03, 0.05, 0.05, 0.05, 0.2]
max_action: [0.06, 0.06, 0.06, 0.3, 0.3, 0.3, 1.0]
chunk_size: 256
