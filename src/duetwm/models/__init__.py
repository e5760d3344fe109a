"""World models: cross-view blocks, the action-conditioned predictor, the variants and the loss.

See ``docs/models.md``. Public API::

    build_world_model(cfg: ModelConfig, enc_dim, patch_grid, encoder=None) -> WorldModel
    IndependentDualView({"side": m_side, "wrist": m_wrist})
    prediction_loss(model, z, states, actions) -> (total, terms)

Torch-backed names are imported lazily, so ``duetwm.models.config`` (used by the config loader)
does not import torch.
"""

from duetwm._lazy import lazy_exports
from duetwm.models.config import VARIANTS, VIEWS, ModelConfig

_LAZY = {
    "CrossView": "duetwm.models.crossview",
    "CrossViewBlock": "duetwm.models.crossview",
    "prediction_loss": "duetwm.models.loss",
    "ActionConditionedPredictor": "duetwm.models.predictor",
    "KVCache": "duetwm.models.predictor",
    "IndependentDualView": "duetwm.models.world_model",
    "WorldModel": "duetwm.models.world_model",
    "build_world_model": "duetwm.models.world_model",
}

__all__ = ["VARIANTS", "VIEWS", "ModelConfig", *_LAZY]


__getattr__ = lazy_exports(__name__, _LAZY)
