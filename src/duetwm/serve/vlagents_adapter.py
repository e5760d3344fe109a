"""A VLAgents agent for the duetwm planner (optional extra: ``pip install duetwm[vlagents]``).

VLAgents (PyPI ``vlagents``) serves an ``Agent`` over rpyc; its ``RemoteAgent`` client (and the
Robot Control Stack evaluation loop) sends ``Obs`` with one arm's ``SingleObs`` (cameras
``rgb_side`` / ``rgb_wrist``, ``xyzrpy`` pose, optional ``joints``, ``gripper``) and executes the
returned chunk of ``SingleAct`` (``action`` + ``gripper``). :class:`DuetAgent` maps that onto the
protocol-agnostic :class:`duetwm.serve.policy.PolicySession`, safety filter included.

Goals: ``Obs.goal_image`` (``[2, H, W, 3]``, side then wrist; ``[H, W, 3]`` for a single-view model)
is encoded and used exactly as a goal sent with an openpi ``reset``: a goal image that differs from the
last one starts a new episode with it; the same image sent again with every observation changes nothing.

Conventions: VLAgents / RCS use ``gripper = 1`` for open and ``0`` for closed (the opposite of
DROID and of duetwm, where 0 = open); the agent converts both ways. Actions (``action_mode``):
``xyzrpy`` = absolute end-effector target pose per control step (RCS Cartesian control),
``joints`` = joint position targets (needs ``joints`` in the observation).

Security: VLAgents' transport is rpyc, and its client connects with ``allow_pickle=True``; rpyc
exposes remote objects and pickle can run code. Use it on trusted networks only (loopback, a lab
LAN, an SSH tunnel). :func:`serve_vlagents` at least binds to 127.0.0.1 by default and starts the
rpyc server with pickling and public attributes off on the server side.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from typing import Any

import numpy as np

from duetwm.core import VIEWS
from duetwm.errors import DuetError, require

require("vlagents", "vlagents", "duet serve --protocol vlagents")
from vlagents import register_agent  # noqa: E402  (after the extra check)
from vlagents.policies.interface import Act, Agent, Obs  # noqa: E402

from duetwm.serve.policy import Goal, Observation, Policy, RequestError, build_policy, image_from, vector_from

log = logging.getLogger("duetwm.serve")

AGENT_NAME = "duetwm"


class DuetAgent(Agent):
    """VLAgents ``Agent`` running the duetwm planner + safety filter.

    Args:
        policy: a ready :class:`Policy` (programmatic use); or build one in :meth:`initialize` from
            ``checkpoint`` + ``goal`` (what ``vlagents start-server duetwm --kwargs '{...}'`` passes).
        checkpoint: run / checkpoint directory (used when ``policy`` is None).
        goal: goal folder or ``[side, wrist]`` files (used when ``policy`` is None).
        action_mode: ``xyzrpy`` (absolute eef targets) or ``joints``.
        side_camera / wrist_camera: camera names in ``SingleObs.cameras``.
        device: torch device when building from a checkpoint.
        plan: planner preset laid over the checkpoint's plan when building from it (``realtime``, the
            serving default, or ``checkpoint``; see :func:`duetwm.serve.policy.build_policy`).
        compile: a ``torch.compile`` backend (``inductor``) for the model built from ``checkpoint``, which then
            compiles in :meth:`initialize` with one warm-up planning step (``duet serve --compile``); ``None``:
            eager.
    """

    def __init__(
        self,
        policy: Policy | None = None,
        checkpoint: str | None = None,
        goal: str | list[str] | None = None,
        action_mode: str = "xyzrpy",
        side_camera: str = "rgb_side",
        wrist_camera: str = "rgb_wrist",
        device: str = "cpu",
        plan: str = "realtime",
        compile: str | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            default_checkpoint_path=checkpoint or "",
            checkpoint_path=checkpoint,
            checkpoint_step=kwargs.pop("checkpoint_step", None),
        )
        if kwargs:
            raise DuetError(f"DuetAgent got unknown argument(s) {sorted(kwargs)}")
        if action_mode not in ("xyzrpy", "joints"):
            raise DuetError(f"action_mode {action_mode!r}: must be 'xyzrpy' or 'joints'")
        if policy is None and checkpoint is None:
            raise DuetError("DuetAgent needs a policy or a checkpoint")
        if compile and policy is not None:
            raise DuetError(
                "DuetAgent: compile applies to a policy built from checkpoint; compile a ready policy yourself"
            )
        self.policy = policy
        self._goal = goal
        self._device = device
        self._plan = plan
        self._compile = compile
        self.action_mode = action_mode
        self.side_camera, self.wrist_camera = side_camera, wrist_camera
        self.session = None
        self._goal_digest: bytes | None = None  # of the last goal_image taken (sent again: no reset)
        self._lock = threading.Lock()

    def initialize(self) -> None:
        """Heavy set-up (model, encoder, goal latents, robot model); VLAgents calls it in a thread."""
        if self.policy is None:
            goal = [self._goal] if isinstance(self._goal, str) else self._goal
            self.policy = build_policy(
                checkpoint=self.checkpoint_path, goal=goal, plan=self._plan, device=self._device, compile=self._compile
            )
        want = "joint" if self.action_mode == "joints" else "eef"
        if self.policy.cfg.action_space != want:
            from dataclasses import replace

            self.policy.cfg = replace(self.policy.cfg, action_space=want)
        self.session = self.policy.new_session("vlagents")

    def reset(self) -> None:
        """New episode, same goal."""
        with self._lock:
            if self.session is None:
                self.initialize()
            self.session.reset()

    def _observation(self, obs: Obs) -> tuple[str, Observation]:
        robot, single = self._require_single_arm(obs)
        cfg = self.policy.cfg
        cams = {"side": self.side_camera, "wrist": self.wrist_camera}
        images = {}
        for v in self.policy.views:
            if cams[v] not in single.cameras:
                raise RequestError(f"observation lacks camera '{cams[v]}' ({v} view); has {sorted(single.cameras)}")
            images[v] = image_from(cams[v], np.asarray(single.cameras[cams[v]]), cfg)
        if single.xyzrpy is None and single.joints is None:
            raise RequestError("observation needs 'xyzrpy' (end-effector pose) or 'joints'")
        pose = None if single.xyzrpy is None else vector_from("xyzrpy", single.xyzrpy, 6)
        joints = None if single.joints is None else vector_from("joints", single.joints, 7)
        open_ = 1.0 if single.gripper is None else float(vector_from("gripper", single.gripper, 1)[0])
        return robot, Observation(images, joints, 1.0 - open_, pose)  # VLAgents 1 = open -> duetwm 0 = open

    def _new_goal(self, obs: Obs) -> tuple[Goal | None, bytes | None]:
        """A new goal from ``obs.goal_image`` (``None`` when absent or the same as the last one)."""
        if obs.goal_image is None:
            return None, None
        arr = np.asarray(obs.goal_image)
        digest = hashlib.sha256(str((arr.shape, arr.dtype.str)).encode() + arr.tobytes()).digest()
        if digest == self._goal_digest:
            return None, None
        views = self.policy.views
        if arr.ndim == 3 and len(views) == 1:
            images = {views[0]: image_from("goal_image", arr, self.policy.cfg)}
        elif arr.ndim == 4 and arr.shape[0] == len(VIEWS):
            frames = {v: arr[i] for i, v in enumerate(VIEWS)}
            images = {
                v: np.array(image_from(f"goal_image[{VIEWS.index(v)}]", frames[v], self.policy.cfg)) for v in views
            }
        else:
            raise RequestError(
                f"'goal_image' has shape {list(arr.shape)}; expected [{len(VIEWS)}, H, W, 3] (the {' and '.join(VIEWS)} "
                "goal images stacked in that order)" + (" or [H, W, 3]" if len(views) == 1 else "")
            )
        return Goal(images), digest

    def act(self, obs: Obs) -> Act:
        """One planning step -> a chunk of ``N`` control-step actions."""
        super().act(obs)  # step counter, instruction, image payload decoding (shared memory / JPEG)
        with self._lock:
            if self.session is None:
                self.initialize()
            robot, o = self._observation(obs)
            goal, digest = self._new_goal(obs)
            if goal is not None:  # as an openpi reset with goal images: a new episode towards it
                self.session.reset(goal)
                self._goal_digest = digest
            step = self.session.infer(o)
        grippers = 1.0 - np.clip(step.targets[:, 6], 0.0, 1.0)  # back to VLAgents' 1 = open
        if self.action_mode == "joints":
            actions = step.actions[:, :7]
        else:
            actions = step.targets[:, :6]  # absolute xyzrpy targets (hold = current pose)
        info = {
            "status": step.status,
            "reason": step.reason,
            "episode": step.info["episode"],
            "step": step.info["step"],
        }
        infos = [dict(info) for _ in range(len(actions))]
        return self._chunk_act(robot, actions, grippers=grippers, infos=infos, done=step.status == "stopped")


register_agent(AGENT_NAME, DuetAgent)


def serve_vlagents(agent: DuetAgent, host: str = "127.0.0.1", port: int = 8080):
    """An rpyc server for ``agent`` the VLAgents ``RemoteAgent`` can talk to; call ``.start()`` (blocking).

    Returns the ``rpyc.ThreadedServer`` (``.port`` is the bound port, ``.close()`` stops it).
    The server side refuses pickled payloads and public attribute access; the VLAgents protocol
    itself only passes JSON strings.
    """
    import rpyc
    from vlagents.server import AgentService

    service = AgentService(agent, AGENT_NAME)
    return rpyc.ThreadedServer(
        service,
        hostname=host,
        port=port,
        protocol_config={
            "allow_pickle": False,
            "allow_public_attrs": False,
            "allow_setattr": False,
            "allow_delattr": False,
        },
    )
