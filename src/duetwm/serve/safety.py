"""The safety filter between the planner and the robot, and the JSON-lines decision log.

A proposal is the sequence of end-effector target poses the robot would be commanded to, one per
control step (the planned 0.25 s steps interpolated to the control rate). It is rejected, with the
first failing reason, when a target

- is not finite (``non_finite``),
- goes below the table top plus a margin (``below_table``),
- leaves the workspace box (``workspace``),
- moves or turns more than the per-planning-step limit (``step_limit``),
- has no inverse-kinematics solution on the Franka model (``no_ik``),
- needs a joint inside the joint-limit margin (``joint_limits``),
- needs a joint to move more than ``max_joint_step`` in one control step (``joint_step``),
- puts the arm into itself or its base (``self_collision``, on the MuJoCo Franka model),
- is near a singularity: manipulability below the threshold (``singularity``).

The caller (:class:`duetwm.serve.policy.PolicySession`) replans or holds on a rejection and asks
:meth:`SafetyFilter.record` whether the episode must stop (after ``max_consecutive_unsafe``
planning steps in a row without a safe proposal, 3 as in the paper).
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from duetwm import geometry as G
from duetwm.serve.config import SafetyConfig

log = logging.getLogger("duetwm.serve")

REASONS = (
    "non_finite",
    "below_table",
    "workspace",
    "step_limit",
    "no_ik",
    "joint_limits",
    "joint_step",
    "self_collision",
    "singularity",
)


class Kinematics(Protocol):
    """What the filter needs from a robot model (``duetwm.sim.kinematics.PandaKinematics`` provides it)."""

    joint_limits: np.ndarray  # [7, 2] (lower, upper)
    model: Any  # its ``mujoco.MjModel``: the self-collision check poses the arm in it

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def ik(self, pos: np.ndarray, quat: np.ndarray, q_init: np.ndarray | None = None, **kw) -> np.ndarray | None: ...

    def manipulability(self, q: np.ndarray) -> float: ...


@dataclass
class Verdict:
    """The filter's answer for one proposal.

    Attributes:
        safe: every target passed every check.
        reason: ``"ok"`` or the first failing check (one of :data:`REASONS`).
        detail: human-readable explanation naming the control step and the offending value.
        joints: joint targets ``[N, 7]`` when the robot model was used and every target had an IK
            solution up to the failure (``None`` otherwise).
        ik_ms: milliseconds of the check spent in inverse kinematics (the rest is the other checks).
    """

    safe: bool
    reason: str = "ok"
    detail: str = ""
    joints: np.ndarray | None = None
    ik_ms: float = 0.0


def _pose_matrix(pose: np.ndarray) -> np.ndarray:
    return G.euler_to_matrix(np.asarray(pose[3:6], dtype=np.float64))


class SelfCollision:
    """Penetrating contacts of a MuJoCo robot model at given arm joints (own ``MjData``; one per thread).

    Pairs of bodies that both belong to the gripper (named ``gripper*``) are ignored: the 2F-85's
    linkage overlaps by design. Any other contact with negative distance is a collision.
    """

    def __init__(self, model, joint_names):
        import mujoco

        self._mj = mujoco
        self.model = model
        self.data = mujoco.MjData(model)
        self._qadr = np.array([model.joint(n).qposadr[0] for n in joint_names])
        names = [model.body(int(b)).name for b in model.geom_bodyid]
        self._geom_body = names
        self._gripper = np.array([n.startswith("gripper") for n in names])

    def contacts(self, q: np.ndarray) -> list[tuple[str, str, float]]:
        """``(body_a, body_b, penetration_m)`` of every colliding pair at joints ``q [7]``."""
        d = self.data
        d.qpos[:] = self.model.qpos0
        d.qpos[self._qadr] = q
        self._mj.mj_forward(self.model, d)
        out = []
        for i in range(d.ncon):
            c = d.contact[i]
            if c.dist >= 0 or (self._gripper[c.geom1] and self._gripper[c.geom2]):
                continue
            out.append((self._geom_body[c.geom1], self._geom_body[c.geom2], float(-c.dist)))
        return out


class SafetyFilter:
    """Checks proposals against :class:`SafetyConfig` and counts consecutive unsafe planning steps.

    Args:
        cfg: limits.
        kinematics: robot model for IK, joint limits and manipulability (``None``: only the
            Cartesian checks run; joint-space output then is impossible).
    """

    def __init__(self, cfg: SafetyConfig, kinematics: Kinematics | None = None):
        self.cfg = cfg
        self.kin = kinematics
        self.consecutive_unsafe = 0
        self._ik_seconds = 0.0
        self.collision = None
        if cfg.check_self_collision and kinematics is not None:
            from duetwm.sim.kinematics import ARM_JOINTS

            self.collision = SelfCollision(kinematics.model, ARM_JOINTS)

    # -------------------------------------------------------------- state
    def reset(self) -> None:
        """A new episode: forget the unsafe streak."""
        self.consecutive_unsafe = 0

    def record(self, safe: bool) -> bool:
        """Count one planning step's outcome; True when the episode must stop now."""
        self.consecutive_unsafe = 0 if safe else self.consecutive_unsafe + 1
        return self.consecutive_unsafe >= self.cfg.max_consecutive_unsafe

    # -------------------------------------------------------------- checks
    def _cartesian(self, prev: np.ndarray, target: np.ndarray, step: int, boundary: bool) -> tuple[str, str] | None:
        c = self.cfg
        if not np.all(np.isfinite(target)):
            return "non_finite", f"control step {step}: target pose {target.tolist()} is not finite"
        if not c.enabled:
            return None
        z_min = c.table_height + c.table_margin
        if target[2] < z_min:
            return "below_table", (
                f"control step {step}: target z={target[2]:.3f} m is below the table "
                f"({c.table_height:.3f} m + margin {c.table_margin:.3f} m)"
            )
        lo, hi = np.asarray(c.workspace_min), np.asarray(c.workspace_max)
        out = (target[:3] < lo) | (target[:3] > hi)
        if np.any(out):
            axis = "xyz"[int(np.argmax(out))]
            return "workspace", (
                f"control step {step}: target position {np.round(target[:3], 3).tolist()} leaves "
                f"the workspace box on {axis} (min {list(c.workspace_min)}, "
                f"max {list(c.workspace_max)})"
            )
        if boundary:
            d = float(np.linalg.norm(target[:3] - prev[:3]))
            if d > c.max_translation_per_step:
                return "step_limit", (
                    f"control step {step}: moves {d:.3f} m in one planning step "
                    f"(limit {c.max_translation_per_step:.3f} m)"
                )
            ang = float(np.linalg.norm(G.matrix_to_axis_angle(_pose_matrix(target) @ _pose_matrix(prev).T)))
            if ang > c.max_rotation_per_step:
                return "step_limit", (
                    f"control step {step}: turns {ang:.3f} rad in one planning step "
                    f"(limit {c.max_rotation_per_step:.3f} rad)"
                )
        return None

    def _joint(self, q_prev: np.ndarray, target: np.ndarray, step: int) -> tuple[str, str, np.ndarray | None]:
        """IK + joint checks for one target; returns (reason, detail, q) with reason "" if fine."""
        c = self.cfg
        kin = self.kin
        quat = G.euler_to_quat(np.asarray(target[3:6], dtype=np.float64))
        # Search the full joint range; the margin below decides (so "joint_limits" is reported as such).
        t0 = time.perf_counter()
        q = kin.ik(np.asarray(target[:3], dtype=np.float64), quat, q_prev, limit_margin=0.0)
        self._ik_seconds += time.perf_counter() - t0
        if q is not None:
            p, qq = kin.fk(q)
            pos_err = float(np.linalg.norm(p - target[:3]))
            rot_err = float(G.orientation_error(qq, quat))
            if pos_err > c.ik_tolerance_pos or rot_err > c.ik_tolerance_rot:
                q = None
        if q is None:
            return (
                "no_ik",
                (
                    f"control step {step}: no inverse-kinematics solution for target "
                    f"{np.round(target[:6], 3).tolist()}"
                ),
                None,
            )
        if not c.enabled:
            return "", "", q
        lim = np.asarray(kin.joint_limits, dtype=np.float64)
        lo, hi = lim[:, 0] + c.joint_limit_margin, lim[:, 1] - c.joint_limit_margin
        bad = (q < lo) | (q > hi)
        if np.any(bad):
            j = int(np.argmax(bad))
            return (
                "joint_limits",
                (
                    f"control step {step}: joint {j + 1} = {q[j]:.3f} rad is within "
                    f"{c.joint_limit_margin:.3f} rad of its limits "
                    f"[{lim[j, 0]:.3f}, {lim[j, 1]:.3f}]"
                ),
                q,
            )
        dq = np.abs(q - q_prev)
        if float(dq.max()) > c.max_joint_step:
            j = int(np.argmax(dq))
            return (
                "joint_step",
                (
                    f"control step {step}: joint {j + 1} moves {dq[j]:.3f} rad in one control step "
                    f"(limit {c.max_joint_step:.3f} rad)"
                ),
                q,
            )
        if self.collision is not None:
            hits = self.collision.contacts(q)
            if hits:
                a, b, depth = max(hits, key=lambda h: h[2])
                return (
                    "self_collision",
                    (
                        f"control step {step}: {a} collides with {b} "
                        f"({1000 * depth:.1f} mm deep, {len(hits)} contact(s))"
                    ),
                    q,
                )
        m = float(kin.manipulability(q))
        if m < c.min_manipulability:
            return (
                "singularity",
                (
                    f"control step {step}: manipulability {m:.5f} is below "
                    f"{c.min_manipulability:.5f} (near a singularity)"
                ),
                q,
            )
        return "", "", q

    def check(
        self,
        pose0: np.ndarray,
        targets: np.ndarray,
        q0: np.ndarray | None = None,
        substeps: int = 1,
        need_joints: bool = False,
    ) -> Verdict:
        """Check a proposal.

        Args:
            pose0: current end-effector pose ``[6+]`` (xyz, Euler "xyz") in the robot base frame.
            targets: control-step target poses ``[N, 6+]`` (extra columns, e.g. the gripper, are ignored).
            q0: current joint angles ``[7]`` (enables IK, joint-limit, joint-step and singularity checks).
            substeps: control steps per planning step (the translation / rotation limits apply per
                planning step, at every ``substeps``-th target).
            need_joints: joint targets are required (joint action space); without a robot model or
                ``q0`` the proposal is then rejected as ``no_ik``.

        With ``cfg.enabled`` false only finiteness and (when joints are needed) IK are checked.
        """
        self._ik_seconds = 0.0
        verdict = self._check(pose0, targets, q0, substeps, need_joints)
        verdict.ik_ms = 1000 * self._ik_seconds
        return verdict

    def _check(self, pose0, targets, q0, substeps: int, need_joints: bool) -> Verdict:
        pose0 = np.asarray(pose0, dtype=np.float64)
        targets = np.asarray(targets, dtype=np.float64)
        use_joints = self.kin is not None and q0 is not None
        if need_joints and not use_joints:
            return Verdict(False, "no_ik", "joint targets requested but no robot model / joint positions available")
        joints = []
        prev_boundary = pose0
        q_prev = None if q0 is None else np.asarray(q0, dtype=np.float64)
        for i, target in enumerate(targets):
            boundary = (i + 1) % substeps == 0 or i == len(targets) - 1
            bad = self._cartesian(prev_boundary, target, i, boundary)
            if bad is not None:
                return Verdict(False, bad[0], bad[1], np.array(joints) if joints else None)
            if boundary:
                prev_boundary = target
            if use_joints and (self.cfg.enabled or need_joints):
                reason, detail, q = self._joint(q_prev, target, i)
                if reason:
                    return Verdict(False, reason, detail, np.array(joints) if joints else None)
                joints.append(q)
                q_prev = q
        return Verdict(True, "ok", f"{len(targets)} targets passed", np.array(joints) if joints else None)


@dataclass
class DecisionLog:
    """Every filter / policy decision as one JSON object per line (append mode, flushed per line).

    Thread-safe; also keeps the last ``keep`` records in memory (``records``) and echoes each one to
    the ``duetwm.serve`` logger.

    Args:
        path: JSON-lines file (parent folders are created), or ``None`` for in-memory + logger only.
        keep: records kept in memory.
    """

    path: str | Path | None = None
    keep: int = 1000
    records: deque = field(init=False)

    def __post_init__(self):
        self.records = deque(maxlen=self.keep)
        self._lock = threading.Lock()
        self._fh = None
        if self.path is not None:
            self.path = Path(self.path)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "a", encoding="utf-8")

    def write(self, **record: Any) -> dict:
        """Append one record (a ``time`` field is added); returns it."""
        rec = {"time": round(time.time(), 6), **record}
        line = json.dumps(rec, default=_jsonable, allow_nan=True)
        with self._lock:
            self.records.append(rec)
            if self._fh is not None:
                self._fh.write(line + "\n")
                self._fh.flush()
        level = logging.INFO if rec.get("decision") in ("accept", "reset") else logging.WARNING
        log.log(level, "decision %s", line)
        return rec

    def close(self) -> None:
        with self._lock:
            if self._fh is not None:
                self._fh.flush()
                os.fsync(self._fh.fileno())
                self._fh.close()
                self._fh = None


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    return str(obj)
