"""Frozen image encoders behind one interface: ``build_encoder(cfg).encode(images) -> [B, P, D]``.

Modules: ``config`` (``EncoderConfig``, no torch), ``build`` (``build_encoder``, ``describe_encoder``),
``base`` (``FrozenEncoder``), ``efficientnet`` and ``hf`` (the backbones).

``describe_encoder(cfg)`` gives width, patch grid and parameter count without loading any weights
(known paper checkpoints are described offline), for ``duet info`` and feature-cache planning.
"""
