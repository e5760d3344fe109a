# DUET-DINO trained on DROID only for 94.5k steps (the paper's training-data study, following V-JEPA 2-AC's
# 94.5k-step DROID run): reach 78% SR, angled reach 72.5% SR in the paper.
# Everything else is paper-duet-dino's. The paper gives only the step count for this run; keeping the
# 4.5k-step warm-up and the 30k-step anneal of the 120k schedule is ours.
# `duet info --config paper-duet-dino-droid` prints the exact parameter counts and FLOPs.
name: paper-duet-dino-droid
encoder:
  name: dinov3
  path: facebook/dinov3-vith16plus-pretrain-lvd1689m   # hub id (gated) or a local directory with a save_pretrained checkpoint
  image_size: 224
model:
  variant: duet
  views: [side, wrist]
data:
  # Point the root at your copy of the raw DROID release (62,877 trajectories after filtering in the paper).
  sources:
    - {format: droid-raw, root: data/droid_raw, weight: 1}
train:
  steps: 94500
