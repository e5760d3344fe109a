"""The receding-horizon (MPC) controller: observe, plan, act, log; repeat.

:func:`control_loop` drives any :class:`duetwm.core.Environment` (the simulator, or a test double)
until the step budget runs out (or, if asked, the task succeeds) and logs per step the cost, the
chosen action and the position / orientation errors to the goal pose. Features that observe the
episode are wrappers, not flags inside the loop: :func:`run_episode` adds the video
(:class:`duetwm.plan.recording.RecordVideo`), the progress bar and the JSON record that evaluation wants.

Policies share one small interface (:class:`MPCPolicy`), so the learned planner and the model-free
baselines run through the same loop and are measured the same way:

- :class:`PlannerPolicy`: a world model + :class:`~duetwm.plan.cem.CEMPlanner`; the goal is encoded
  once per goal (once per episode, again when a multi-stage task moves to its next goal), the
  current observation once per planning step;
- :class:`ZeroPolicy` (never moves), :class:`RandomPolicy` (samples the planner's initial proposal),
  :class:`CallablePolicy` (wraps a function ``(obs, goal_state) -> action``, e.g. a scripted oracle).

Multi-stage tasks: when ``env.stage`` changes (e.g. reach -> grasp -> lift) the controller asks the
environment for the new ``goal_observation()`` and resets the policy's goal (and discards the rest of
the executed chunk).
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from duetwm.core import Environment, WorldModel, pose_errors, write_json
from duetwm.encoders.base import channels_first
from duetwm.errors import SimulationUnstable
from duetwm.plan.cem import CEMPlanner, shift_plan
from duetwm.plan.config import PlanConfig

# --------------------------------------------------------------------------------------------- policies


@torch.no_grad()
def encode_observation(model: WorldModel, obs: dict) -> dict[str, torch.Tensor]:
    """Latents ``{view: [P, D]}`` of one observation ``{view: uint8 [H, W, 3], "state": [7]}``."""
    images = {v: channels_first(obs[v])[None] for v in model.views if v in obs}  # {v: [1, 3, H, W]}
    states = torch.as_tensor(np.asarray(obs["state"], dtype=np.float32))[None]  # [1, 7]
    z = model.encode(images, states)  # {v: [1, P, D]}
    return {v: z[v][0] for v in model.views}


class MPCPolicy:
    """What the MPC loop drives: ``set_goal(goal_obs)`` then ``act(obs) -> (actions [m, 7], info)``."""

    name = "policy"

    def set_goal(self, goal_obs: dict) -> None:
        self.goal_obs = goal_obs

    def act(self, obs: dict) -> tuple[np.ndarray, dict]:
        raise NotImplementedError


class PlannerPolicy(MPCPolicy):
    """Latent planning with a world model: encodes, plans with CEM/MPPI, returns the first m actions.

    Args:
        model: the world model (:class:`duetwm.core.WorldModel`).
        cfg: planner settings (``execute`` = m, ``warm_start``).
        seed: seed of the planner's ``torch.Generator`` for this episode (shared across models).
    """

    name = "cem"

    def __init__(self, model: WorldModel, cfg: PlanConfig, seed: int = 0):
        self.model = model
        self.cfg = cfg
        self.planner = CEMPlanner(cfg)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.goal_z = None
        self.prev_plan = None

    def set_goal(self, goal_obs: dict) -> None:
        super().set_goal(goal_obs)
        self.goal_z = encode_observation(self.model, goal_obs)  # once per goal
        self.prev_plan = None

    def act(self, obs: dict) -> tuple[np.ndarray, dict]:
        t0 = time.perf_counter()
        z = encode_observation(self.model, obs)  # once per step
        t_enc = time.perf_counter() - t0
        init = (
            shift_plan(self.prev_plan, self.cfg.execute)
            if (self.cfg.warm_start and self.prev_plan is not None)
            else None
        )
        res = self.planner.plan(
            self.model,
            z,
            torch.as_tensor(obs["state"], dtype=torch.float32),
            self.goal_z,
            self.generator,
            init_mean=init,
        )
        self.prev_plan = res.actions
        info = {
            "cost": res.cost,
            "view_costs": res.info["view_costs"],
            "best_sample_cost": res.info["best_sample_cost"],
            "plan_seconds": res.info["seconds"],
            "encode_seconds": t_enc,
        }
        return res.actions[: self.cfg.execute].numpy().astype(np.float64), info


class ZeroPolicy(MPCPolicy):
    """Baseline that never moves (its final error is the initial error)."""

    name = "zero"

    def act(self, obs):
        return np.zeros((1, 7)), {}


class RandomPolicy(MPCPolicy):
    """Baseline that executes samples of the planner's initial proposal ``N(0, init_std)``, clipped."""

    name = "random"

    def __init__(self, cfg: PlanConfig, seed: int = 0):
        self.std = np.asarray(cfg.init_std, dtype=np.float64)
        self.bound = np.asarray(cfg.max_action, dtype=np.float64)
        self.rng = np.random.default_rng(int(seed))

    def act(self, obs):
        return np.clip(self.rng.normal(0.0, self.std)[None], -self.bound, self.bound), {}


class CallablePolicy(MPCPolicy):
    """Wraps ``fn(obs, goal_obs) -> action [7]`` (e.g. the simulator's scripted oracle)."""

    def __init__(self, fn: Callable, name: str = "oracle"):
        self.fn, self.name = fn, name

    def act(self, obs):
        return np.asarray(self.fn(obs, self.goal_obs), dtype=np.float64).reshape(1, 7), {}


# ------------------------------------------------------------------------------------------- the loop


def control_loop(env: Environment, policy: MPCPolicy, seed: int, budget: int, stop_on_success: bool = False) -> dict:
    """One closed-loop episode of at most ``budget`` steps: observe, plan, act, log.

    The policy returns a chunk of actions per planning step; they are executed one by one until the
    chunk ends, the budget is spent, the episode succeeds (``stop_on_success``) or the task moves to
    its next stage (then the policy gets the new goal and plans again).

    Returns ``{"success", "unstable_step", "steps", "final_position_error" (m), "final_orientation_error"
    (deg), "stages", "seconds", "log": [per-step dicts]}``; ``unstable_step`` is the step in which the
    environment raised :class:`~duetwm.errors.SimulationUnstable` (``None``: none): the episode ends
    there and counts as a failure, with the errors of the last good observation.
    """
    t0 = time.perf_counter()
    obs = env.reset(seed)  # observe
    goal, goal_stage = env.goal_observation(), env.stage.name
    policy.set_goal(goal)
    log, steps, success, unstable = [], 0, False, None
    while steps < budget and not (stop_on_success and success) and unstable is None:
        actions, plan_info = policy.act(obs)  # plan
        for action in actions[: budget - steps]:
            try:
                obs, info = env.step(np.asarray(action, dtype=np.float64))  # act
            except SimulationUnstable:
                unstable = steps + 1  # the physics blew up: the run ends here as a failure
                break
            steps += 1
            success = bool(info.get("episode_success", success or info.get("success", False)))
            pos, ang = pose_errors(obs["state"], goal["state"], angle_unit="deg")
            log.append(
                {
                    "step": steps,
                    "action": [float(a) for a in action],
                    "position_error": pos,  # log
                    "orientation_error": ang,
                    "success": success,
                    **plan_info,
                    **({"stage": info["stage"]} if "stage" in info else {}),
                }
            )
            if stop_on_success and success:
                break
            if env.stage.name != goal_stage:  # a multi-stage task moved on: plan towards its next goal
                goal, goal_stage = env.goal_observation(), env.stage.name
                policy.set_goal(goal)
                break
    pos, ang = pose_errors(obs["state"], goal["state"], angle_unit="deg")
    stages = {} if unstable else {s["stage"]: bool(s["success"]) for s in env.episode_summary()["stages"]}
    return {
        "policy": policy.name,
        "seed": int(seed),
        "success": unstable is None and bool(env.episode_summary()["success"]),
        "unstable_step": unstable,
        "steps": steps,
        "final_position_error": pos,
        "final_orientation_error": ang,
        "stages": stages if len(stages) > 1 else {},
        "seconds": time.perf_counter() - t0,
        "log": log,
    }


def run_episode(
    env: Environment,
    policy: MPCPolicy,
    seed: int,
    max_steps: int | None = None,
    video: str | Path | None = None,
    log_path: str | Path | None = None,
    stop_on_success: bool = False,
    progress: bool = False,
) -> dict:
    """:func:`control_loop` with the task's budget and the wrappers evaluation asks for; returns the record.

    Args:
        env: the environment (:class:`duetwm.core.Environment`).
        policy: what chooses the actions.
        seed: episode seed passed to ``env.reset``.
        max_steps: step budget (``None``: ``env.episode_steps``, the task's budget).
        video: MP4 path for ``side | wrist | goal side | goal wrist`` frames (``None``: no video).
        log_path: where to write the record as JSON (``None``: not written).
        stop_on_success: end the episode at the first success (default: run the whole budget, so the
            final errors include what happens after success, as in the paper).
        progress: a tqdm bar over the steps.

    Returns:
        ``{"success", "steps", "final_position_error" (m), "final_orientation_error" (deg), "stages",
        "seconds", "log": [per-step dicts]}``; ``stages`` maps each stage of a multi-stage task to its success.
    """
    from duetwm.plan.recording import ProgressBar, RecordVideo

    budget = int(max_steps if max_steps is not None else env.episode_steps)
    with contextlib.ExitStack() as stack:
        if video:
            env = stack.enter_context(RecordVideo(env, video))
        if progress:
            env = stack.enter_context(ProgressBar(env, budget, desc=f"{policy.name} seed {seed}"))
        record = control_loop(env, policy, seed, budget, stop_on_success)
    if log_path:
        write_json(log_path, record, indent=1)
    return record
