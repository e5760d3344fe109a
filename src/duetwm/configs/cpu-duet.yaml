# DUET on the CPU: cross-view blocks (1 per view) + two small predictor heads trained jointly.
# A small configuration that trains and plans on a 2-core CPU with the offline default encoder
# (pretrained EfficientNet-Lite0, block 10 at 128 px: an 8x8 grid of 112-dim patches, 66 tokens per frame).
# Compute (`duet info --config cpu-duet` prints the exact numbers): about 0.12 GFLOP (0.14 with cross-view blocks) per predictor step per
# sample and view, so one planning step (128 samples x 2 iterations x horizon 1 x views) costs
# about 35 GFLOP per view, about 0.6 s per view on 2 cores (measured about 60 GFLOP/s in fp32).
# Training: 4-frame clips (3 teacher-forced steps + K=2 autoregressive), batch 16: 72 GFLOP forward +
# backward per step with two views (31 with one), about 1 s (0.5 s) per step here.
# Fields not written here keep the code defaults.
name: cpu-duet
encoder:
  name: efficientnet-lite0
  image_size: 128
  block: 10
model:
  variant: duet
  views: [side, wrist]
  depth: 4
  width: 128
  heads: 4
  xattn_depth: 1
  xattn_heads: 4
  max_frames: 16
data:
  sources:
    - {format: lerobot, root: data/sim}   # what `duet collect --out data/sim` writes
  frames: 4
  num_workers: 0
train:
  steps: 600
  batch_size: 16
  lr: 1.0e-3
  warmup_start_lr: 1.0e-4
  warmup_steps: 25      # about 4% of the steps (the paper: 4.5k of 120k = 3.75%)
  anneal_steps: 150     # the last 25%, as the paper's 30k of 120k
  val_every: 100
  log_every: 10
  ckpt_every: 100
plan:
  samples: 128
  topk: 16
  iterations: 2
  horizon: 1
  chunk_size: 256
