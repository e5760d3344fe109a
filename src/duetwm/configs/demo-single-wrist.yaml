# Single-view wrist baseline for `duet demo` (same sizes as demo-duet, one head).
# Sized so that the whole demo (collect, encode, train two models, evaluate) fits 15 minutes on
# 2 CPU cores: EfficientNet-Lite0 block 10 at 128 px (8x8 patches x 112), depth-2 width-64 heads,
# 4-frame clips of 4 FPS data, batch 16, 1200 steps (the demo preset's; ~15 GFLOP per DUET step);
# planning 64 samples x 2 iterations, horizon 1 (~7.4 GFLOP per DUET planning step).
# `duet demo` sets data.sources to the dataset it collects and may shorten train.steps (--quick).
name: demo-single-wrist
encoder:
  name: efficientnet-lite0
  image_size: 128
  block: 10
model:
  variant: single
  views: [wrist]
  depth: 2
  width: 64
  heads: 4
  mlp_ratio: 4.0
  xattn_depth: 1
  xattn_heads: 4
  xattn_mlp_ratio: 1.0
  max_frames: 8
  action_scale: [0.06, 0.06, 0.06, 0.3, 0.3, 0.3, 1.0]   # inputs in [-1, 1] (see docs/results.md)
  state_encoding: sincos   # continuous where the pointing-down roll wraps at +-pi
  residual: true           # the head predicts the change of its input latents (ours)
data:
  sources:
    - {format: lerobot, root: runs/demo/data}   # what `duet demo` collects
  frames: 4
  fps: 4.0
  val_fraction: 0.05
  num_workers: 0
train:
  steps: 1200
  batch_size: 16
  lr: 3.0e-3   # twice the study's: the demo's heads then move more with the action (docs/results.md)
  warmup_start_lr: 1.0e-4
  warmup_steps: 60
  anneal_steps: 300
  val_every: 300
  log_every: 20
  ckpt_every: 300
  keep_last: 1
plan:
  samples: 64
  topk: 8
  iterations: 2
  horizon: 1
  temperature: 0.1
  # full 7-DoF sampling; rotations std 0.05 rad, half the study's: with 0.1 the demo's weakly
  # action-sensitive heads let the yaw random-walk after arrival (docs/results.md, "The demo preset")
  init_std: [0.03, 0.03, 0.03, 0.05, 0.05, 0.05, 0.2]
  max_action: [0.06, 0.06, 0.06, 0.3, 0.3, 0.3, 1.0]   # the simulator's per-step limits
  chunk_size: 256
