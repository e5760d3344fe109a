# DUET-V-JEPA fine-tuned from Meta's V-JEPA 2-AC: both predictor heads start from the official predictor
# (train.init_heads_from), the cross-view blocks from scratch. Ours: the paper trains DUET-VJEPA from a
# random init; this preset is the way to start it from V-JEPA 2-AC instead (docs/training.md).
# The heads keep V-JEPA 2-AC's conventions so its weights mean what they meant: the official RoPE layout
# (model.rope vjepa2), raw 7-D states and actions, V-JEPA 2 ViT-g/16 at 256 px (305,213,824 parameters
# per head, 47,621,376 per cross-view stack). The schedule is paper-duet-vjepa's.
# `duet info --config paper-duet-vjepa-from-vjepa2ac` prints the exact parameter counts and FLOPs.
name: paper-duet-vjepa-from-vjepa2ac
encoder:
  name: vjepa2
  path: facebook/vjepa2-vitg-fpc64-256   # hub id or a local directory with a save_pretrained checkpoint
  image_size: 256
model:
  variant: duet
  views: [side, wrist]
  rope: vjepa2
  state_encoding: raw
data:
  sources:
    - {format: droid-raw, root: data/droid_raw, weight: 62877}
    - {format: roboarena, root: data/roboarena, weight: 5856}
train:
  init_heads_from: checkpoints/vjepa2-ac-vitg.pt   # the official file ({"encoder": ..., "predictor": ...})
