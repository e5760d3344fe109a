"""Embedding analyses of the paper: latent-change curves and patch-wise L1 correspondence maps (docs/analysis.md).

``core`` holds the numbers as pure tensor functions; ``latents`` and ``patches`` run them on episodes,
encoders and world models and write figures (PNG/PDF), JSON, CSV and npz; ``cli`` adds ``duet analyze``.
"""
