# Single-view wrist baseline of the CPU study (one head on the wrist camera).
# One row of `duet study --preset cpu` (duetwm/eval/study.py), which points data.sources at the goal-free
# data it collects and sets train.steps. The four study presets share every size and setting; only the
# variant and views differ. EfficientNet-Lite0 block 10 at 128 px (8x8 patches x 112 channels, 66 tokens
# per frame); depth-3 width-96 heads (`duet info --config study-single-wrist` prints parameters and FLOPs).
# Inputs are normalised (model.action_scale: the simulator's per-step limits; model.state_encoding:
# sincos, continuous where the pointing-down gripper's roll wraps at +-pi): see docs/results.md for
# the ablation; model.residual: the head predicts the change of its input latents. Planning: CEM 64 samples, top-8, 2 iterations, horizon 1, full 7-DoF sampling.
name: study-single-wrist
encoder:
  name: efficientnet-lite0
  image_size: 128
  block: 10
model:
  variant: single
  views: [wrist]
  depth: 3
  width: 96
  heads: 4
  mlp_ratio: 4.0
  xattn_depth: 1
  xattn_heads: 4
  xattn_mlp_ratio: 2.0
  max_frames: 8
  action_scale: [0.06, 0.06, 0.06, 0.3, 0.3, 0.3, 1.0]
  state_encoding: sincos
  residual: true          # the head predicts the change (ours; see docs/results.md)
data:
  sources:
    - {format: lerobot, root: runs/study/data}   # what `duet study` collects
  frames: 4
  fps: 4.0
  val_fraction: 0.1
  num_workers: 0
train:
  steps: 1500
  batch_size: 16
  lr: 1.5e-3
  warmup_start_lr: 1.0e-4
  warmup_steps: 75
  anneal_steps: 375
  val_every: 375
  val_clips: 64
  log_every: 25
  ckpt_every: 375
  keep_last: 1
plan:
  samples: 64
  topk: 8
  iterations: 2
  horizon: 1
  temperature: 0.1
  init_std: [0.03, 0.03, 0.03, 0.1, 0.1, 0.1, 0.2]
  max_action: [0.06, 0.06, 0.06, 0.3, 0.3, 0.3, 1.0]   # the simulator's per-step limits
  chunk_size: 256
