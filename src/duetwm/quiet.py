"""The known-harmless messages of third-party libraries, silenced in this one place.

Each entry names the library and the exact message, so nothing else is hidden: other robosuite
warnings and errors, MuJoCo's own warnings and every exception still reach the user.

- robosuite, on import: the private macro file (three lines), ``robosuite_models`` and the mink IK for
  the GR1 humanoid (optional robots duetwm never uses); per environment: five lines saying the Panda has
  no left arm, torso, head, base or legs for the default controller config; and its INFO lines.
- GLFW: ``GLFWError`` warnings when GLFW is not the chosen MuJoCo backend (it is only probed, e.g. by
  ``mujoco.viewer``). With ``MUJOCO_GL=glfw`` they explain a real failure and are kept.
- transformers: the "Loading weights" progress bar of ``from_pretrained`` (download bars are kept).
"""

from __future__ import annotations

import logging
import os
import warnings

ROBOSUITE_LOGGER = "robosuite_logs"
ROBOSUITE_HARMLESS = (
    "No private macro file found!",
    "It is recommended to use a private macro file",
    "To setup, run: python ",
    "Could not import robosuite_models.",
    "Could not load the mink-based whole-body IK.",
    'The config has defined for the controller "',  # per environment: the Panda has no left/torso/head/... part
)
TRANSFORMERS_HARMLESS_BARS = ("Loading weights",)


class _DropRobosuiteNoise(logging.Filter):
    """Drops robosuite's INFO/DEBUG records and the warnings listed in ``ROBOSUITE_HARMLESS``."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.WARNING:
            return False
        return not (record.levelno == logging.WARNING and str(record.msg).startswith(ROBOSUITE_HARMLESS))


_ROBOSUITE_FILTER = _DropRobosuiteNoise()


def quiet_robosuite() -> None:
    """Install the robosuite filter (before robosuite is imported: its import logs the first lines)."""
    logger = logging.getLogger(ROBOSUITE_LOGGER)
    if _ROBOSUITE_FILTER not in logger.filters:
        logger.addFilter(_ROBOSUITE_FILTER)


def quiet_glfw() -> None:
    """Ignore ``GLFWError`` warnings unless GLFW is the MuJoCo backend in use."""
    if os.environ.get("MUJOCO_GL", "").lower() not in ("", "glfw"):
        warnings.filterwarnings("ignore", module="glfw")


def _skip_harmless_bars(factory, args, kwargs):
    if kwargs.get("desc") in TRANSFORMERS_HARMLESS_BARS:
        kwargs = {**kwargs, "disable": True}
    return factory(*args, **kwargs)


def quiet_transformers() -> None:
    """Hide the progress bars listed in ``TRANSFORMERS_HARMLESS_BARS`` (call after importing transformers)."""
    from transformers.utils import logging as hf_logging

    hf_logging.set_tqdm_hook(_skip_harmless_bars)


def quiet_known_noise() -> None:
    """Everything above that needs no import of the noisy library (the CLI and the sim package call it)."""
    quiet_robosuite()
    quiet_glfw()
