# Single-view baseline: wrist camera only, V-JEPA 2 ViT-g/16.
# Fields not written here keep the code defaults. The paper's: predictor heads of depth 24, width 1024,
# 16 heads, MLP ratio 4 (305,213,824 parameters each on V-JEPA 2's 1408-wide features); AdamW 120k steps,
# batch 256, lr 4.25e-4; CEM N=800, top-k 50, 2 iterations. Ours (the paper does not give them): 2 cross-view
# blocks per view (47,621,376 parameters per view, DUET only), gradient clipping 1.0, horizon H=1,
# the CEM's initial std and temperature 1.0.
# `duet info --config paper-single-wrist-vjepa` prints the exact parameter counts and FLOPs.
name: paper-single-wrist-vjepa
encoder:
  name: vjepa2
  path: facebook/vjepa2-vitg-fpc64-256   # hub id (gated) or a local directory with a save_pretrained checkpoint
  image_size: 256
model:
  variant: single
  views: [wrist]
data:
  # Point the roots at your copies; weights are the paper's trajectory counts after filtering.
  sources:
    - {format: droid-raw, root: data/droid_raw, weight: 62877}
    - {format: roboarena, root: data/roboarena, weight: 5856}
