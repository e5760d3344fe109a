"""duetwm: cross-view latent world models and latent planning for robot manipulation (DUET-DINO)."""

__version__ = "0.1.0"
