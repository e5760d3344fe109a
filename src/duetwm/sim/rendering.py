"""MuJoCo with its offscreen GL backend: the one place that imports ``mujoco`` for the simulator and opens
renderers. A backend that cannot start raises :class:`~duetwm.errors.RenderingError`, one line naming the
missing system packages and the setup command, instead of MuJoCo's and PyOpenGL's tracebacks.

``duet`` picks ``MUJOCO_GL=egl`` when no display is there (``duetwm.cli.headless_rendering``); EGL on the
CPU is Mesa's, packaged by Debian/Ubuntu as ``EGL_PACKAGES`` (``scripts/setup.sh`` installs them).
"""

from __future__ import annotations

import gc
import os
import sys

from duetwm.errors import RenderingError, require

# Mesa's EGL (libEGL dispatcher, its Mesa vendor, the DRI drivers incl. llvmpipe, GLES). scripts/setup.sh
# installs these (a test checks that it lists them).
EGL_PACKAGES = ("libegl1", "libegl-mesa0", "libgl1-mesa-dri", "libgles2")
OSMESA_PACKAGES = ("libosmesa6",)


def backend() -> str:
    """The MuJoCo GL backend in effect (``MUJOCO_GL``; MuJoCo's default on Linux is ``glfw``)."""
    return os.environ.get("MUJOCO_GL", "").strip().lower() or "glfw"


# MuJoCo fixes its backend when first imported (robosuite later sets MUJOCO_GL=egl in os.environ regardless).
GL_BACKEND = backend()


def fix_hint(gl: str | None = None) -> str:
    """What to do when backend ``gl`` (default: the one MuJoCo was imported with) cannot start."""
    gl = gl or GL_BACKEND
    platform = os.environ.get("PYOPENGL_PLATFORM", "").strip().lower()
    if gl in ("egl", "osmesa") and platform not in ("", gl):
        return f"PYOPENGL_PLATFORM={platform} contradicts MUJOCO_GL={gl}: unset PYOPENGL_PLATFORM"
    if gl == "egl":
        return (
            f"install Mesa's EGL: sudo apt-get install -y {' '.join(EGL_PACKAGES)} "
            "(bash scripts/setup.sh does this), or try MUJOCO_GL=osmesa"
        )
    if gl == "osmesa":
        return f"install OSMesa: sudo apt-get install -y {' '.join(OSMESA_PACKAGES)}, or use MUJOCO_GL=egl"
    return f"MUJOCO_GL={gl} needs a display; on a headless machine unset MUJOCO_GL or set MUJOCO_GL=egl"


def rendering_error(cause: BaseException | str) -> RenderingError:
    """The one-line error for a backend that failed with ``cause``."""
    text = cause if isinstance(cause, str) else f"{type(cause).__name__}: {cause}"
    text = " ".join(str(text).split())
    return RenderingError(GL_BACKEND, text, fix_hint(GL_BACKEND))


try:
    import mujoco  # noqa: E402  (imports the GL backend named by MUJOCO_GL)
except ModuleNotFoundError as e:
    if e.name != "mujoco":
        raise rendering_error(e) from None
    require("mujoco", "sim", "the simulator")  # not installed: MissingExtra naming the extra
except (ImportError, OSError, AttributeError, RuntimeError) as e:
    raise rendering_error(e) from None


def open_renderer(model, height: int, width: int):
    """``mujoco.Renderer(model, height, width)``, or :class:`RenderingError` if no GL context can be made.

    A renderer that fails half-way leaves objects whose ``__del__`` raises again (``AttributeError`` on a
    missing context); those consequences of the reported failure are not printed.
    """
    hook = sys.unraisablehook
    sys.unraisablehook = _ignore
    try:
        try:
            return mujoco.Renderer(model, height, width)
        except (ImportError, OSError, AttributeError, RuntimeError, mujoco.FatalError) as e:
            cause = f"{type(e).__name__}: {e}"
        gc.collect()  # the half-made renderer and GL context go now, quietly
    finally:
        sys.unraisablehook = hook
    raise rendering_error(cause)


def _ignore(unraisable) -> None:
    pass
