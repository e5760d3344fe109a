"""Visual distribution shifts: backgrounds (see ``scene.BACKGROUNDS``), layouts (``tasks.LAYOUTS``) and
seeded side-camera pose perturbations.

A camera perturbation is drawn from ``numpy.random.default_rng(seed)``: a translation uniform in
+-20 cm (x, y) and +-10 cm (z) in the world frame and a rotation with roll / pitch / yaw uniform in
+-11.5 deg applied in the camera's own frame. The same seed gives the same perturbation everywhere.
"""

from __future__ import annotations

import math

import numpy as np

from duetwm import geometry as G
from duetwm.errors import ConfigError
from duetwm.sim.scene import BACKGROUNDS, Background, CameraPose

MAX_SHIFT_XY = 0.20
MAX_SHIFT_Z = 0.10
MAX_ROT = math.radians(11.5)


def get_background(name_or_seed: str | int | None) -> Background:
    """A background by name, or by seed (``int``: one of the five, chosen by ``seed % 5``)."""
    if name_or_seed is None:
        return BACKGROUNDS["default"]
    if isinstance(name_or_seed, (int, np.integer)):
        return BACKGROUNDS[sorted(BACKGROUNDS)[int(name_or_seed) % len(BACKGROUNDS)]]
    if name_or_seed not in BACKGROUNDS:
        raise ConfigError(f"unknown background {name_or_seed!r}; known: {sorted(BACKGROUNDS)}")
    return BACKGROUNDS[name_or_seed]


def camera_perturbation(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(translation ``[3]`` metres, Euler "xyz" ``[3]`` radians) of side-camera perturbation ``seed``."""
    rng = np.random.default_rng([int(seed), 0x5EED])
    dpos = rng.uniform(-1.0, 1.0, 3) * np.array([MAX_SHIFT_XY, MAX_SHIFT_XY, MAX_SHIFT_Z])
    drot = rng.uniform(-MAX_ROT, MAX_ROT, 3)
    return dpos, drot


def perturb_camera(pose: CameraPose, seed: int | None) -> CameraPose:
    """``pose`` moved by perturbation ``seed`` (None: unchanged)."""
    if seed is None:
        return pose
    dpos, drot = camera_perturbation(seed)
    w, x, y, z = pose.quat_wxyz
    r = G.quat_to_matrix(np.array([x, y, z, w])) @ G.euler_to_matrix(drot)  # rotate in the camera frame
    q = G.matrix_to_quat(r)
    return CameraPose(np.asarray(pose.pos) + dpos, np.array([q[3], q[0], q[1], q[2]]), pose.fovy)
