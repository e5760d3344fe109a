"""World models: cross-view blocks, the action-conditioned predictor, the variants and the loss.

See ``docs/models.md``. Public API::

    ModelConfig, VARIANTS                                                   # models/config.py (no torch)
    build_world_model(cfg, enc_dim, patch_grid, encoder=None) -> WorldModel  # models/world_model.py
    join_single_view({"side": m_side, "wrist": m_wrist}) -> WorldModel      # the independent baseline
    prediction_loss(model, z, states, actions) -> (total, terms)            # models/loss.py
"""
