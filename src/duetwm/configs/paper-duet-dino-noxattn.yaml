# Ablation: DUET-DINO without cross-view blocks (two heads trained jointly, joint cost normalisation).
# Fields not written here keep the code defaults. The paper's: predictor heads of depth 24, width 1024,
# 16 heads, MLP ratio 4 (304,951,552 parameters each on DINOv3's 1280-wide features); AdamW 120k steps,
# batch 256, lr 4.25e-4; CEM N=800, top-k 50, 2 iterations. Ours (the paper does not give them): 2 cross-view
# blocks per view (39,360,000 parameters per view, DUET only), gradient clipping 1.0, horizon H=1,
# the CEM's initial std and temperature 1.0.
# `duet info --config paper-duet-dino-noxattn` prints the exact parameter counts and FLOPs.
name: paper-duet-dino-noxattn
encoder:
  name: dinov3
  path: facebook/dinov3-vith16plus-pretrain-lvd1689m   # hub id (gated) or a local directory with a save_pretrained checkpoint
  image_size: 224
model:
  variant: noxattn
  views: [side, wrist]
data:
  # Point the roots at your copies; weights are the paper's trajectory counts after filtering.
  sources:
    - {format: droid-raw, root: data/droid_raw, weight: 62877}
    - {format: roboarena, root: data/roboarena, weight: 5856}
