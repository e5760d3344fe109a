"""Study data that does not know the evaluation goals: random end-effector targets over the workspace.

The paper trains on DROID and evaluates elsewhere, so its models never see the evaluation goals. The
study's data keeps that property in simulation. Each episode (defined by its seed alone, so a killed
collection resumes by skipping the seeds already written):

- picks a scene among the benchmark's scenes (the reach breakfast table, the angled-reach and lift
  tabletops) and, one time in three, a random background, and starts at the home pose like an
  evaluation episode;
- drives to a chain of random targets drawn uniformly over the workspace (x 30-72 cm, y +-35 cm,
  3-45 cm above the table, yaw +-70 deg, roll / pitch +-20 deg from pointing down, gripper open or
  closed at random), at a random speed of 2-6 cm and 0.1-0.3 rad per step, with exploration noise;
- one step in five is a uniformly random action within the simulator's per-step limits, so the data
  shows the effect of every action direction, not only of actions that point at the next target.

No target is aimed at a task's goal pose, and episode seeds start at ``COLLECT_SEED_OFFSET`` so that no
evaluation scene (seeds ``seed + 1000 t + r``) is in the data. One frame per 0.25 s step (4 FPS), the
rate the planner acts at.

Building a scene (its textures, its renderer) takes about 1 s at 128 px, a fifth of a 40-step episode, so
a collection runs the episodes of one scene one after another and each worker keeps its last scene
alive: the dataset holds the episodes grouped by scene, by seed within a scene (:func:`collection_order`).
With W workers a scene is built at most W times (the `cpu` preset's 300 episodes: 90 builds on 2 workers,
284 in seed order).
"""

from __future__ import annotations

import math
from contextlib import ExitStack

import numpy as np

from duetwm.errors import DataError
from duetwm.workers import worker_pool

COLLECT_SEED_OFFSET = 1_000_000
RANDOM_ACTION_P = 0.2


def _scenes() -> list[tuple[str, str | None]]:
    """(task, layout) of every scene the data visits: one reach table, each angled and lift tabletop."""
    from duetwm.sim.tasks import TASKS

    scenes = [("reach_apple", None)]
    scenes += [(n, None) for n, t in TASKS.items() if t.family == "angled_reach"]
    scenes += [(n, None) for n, t in TASKS.items() if t.family == "lift"]
    return scenes


def episode_scene(seed: int) -> dict:
    """``{"task", "layout", "background"}`` of the episode with this seed (deterministic)."""
    from duetwm.sim.scene import BACKGROUNDS

    rng = np.random.default_rng([int(seed), 0x6F1E])
    scenes = _scenes()
    task, layout = scenes[int(rng.integers(len(scenes)))]
    bg = None if rng.random() < 2 / 3 else sorted(BACKGROUNDS)[int(rng.integers(len(BACKGROUNDS)))]
    return {"task": task, "layout": layout, "background": bg}


def scene_key(seed: int) -> tuple:
    """What an environment is built from: episodes with equal keys share one environment."""
    scene = episode_scene(seed)
    return (scene["task"], scene["layout"], scene["background"])


def collection_order(seeds: list[int]) -> list[int]:
    """``seeds`` grouped by scene (in the order each scene first appears), by seed within a scene."""
    first: dict[tuple, int] = {}
    keys = {s: first.setdefault(scene_key(s), len(first)) for s in sorted(seeds)}
    return sorted(seeds, key=lambda s: (keys[s], s))


def random_target(rng: np.random.Generator) -> np.ndarray:
    """A random target pose ``[7]`` over the workspace (see the module docstring)."""
    from duetwm import geometry as G
    from duetwm.sim import tasks as T

    p = rng.uniform([0.30, -0.35, T.TABLE_Z_BASE + 0.03], [0.72, 0.35, T.TABLE_Z_BASE + 0.45])
    tilt = rng.uniform(-0.35, 0.35, 2)
    yaw = rng.uniform(-1.2, 1.2)
    r = (
        G.euler_to_matrix(np.array([0.0, 0.0, yaw]))
        @ G.euler_to_matrix(np.array([tilt[0], tilt[1], 0.0]))
        @ G.euler_to_matrix(T.HOME_STATE[3:6])
    )
    return np.concatenate([p, G.matrix_to_euler(r), [float(rng.random() < 0.5)]])


def goal_free_episode(seed: int, steps: int, image_size: int, env_cache: dict | None = None) -> dict:
    """Run one episode; returns ``{"side", "wrist", "states", "task", "extra"}`` (or ``failed``)."""
    from duetwm import geometry as G
    from duetwm.errors import SimulationUnstable
    from duetwm.sim.env import ACTION_LIMITS, make_env
    from duetwm.sim.oracle import move_towards

    scene = episode_scene(seed)
    key = (*scene_key(seed), image_size)
    env_cache = {} if env_cache is None else env_cache
    if key not in env_cache:
        for old in list(env_cache):  # keep one scene alive: renderers hold GL contexts
            env_cache.pop(old).close()
        env_cache[key] = make_env(
            scene["task"], image_size=image_size, background=scene["background"], layout=scene["layout"]
        )
    env = env_cache[key]
    rng = np.random.default_rng([int(seed), 0x60A1])
    obs = env.reset(int(seed))
    side, wrist, states = [obs["side"]], [obs["wrist"]], [obs["state"]]
    target, left = random_target(rng), int(rng.integers(6, 16))
    speed, turn = rng.uniform(0.02, 0.06), rng.uniform(0.1, 0.3)
    for _ in range(steps - 1):
        s = obs["state"]
        if rng.random() < RANDOM_ACTION_P:
            a = rng.uniform(-ACTION_LIMITS, ACTION_LIMITS)
            a[6] = 0.0
        else:
            a = move_towards(
                s, target, max_pos=speed, max_rot=turn, gripper=target[6] - env.target_state(np.zeros(7))[6]
            )
            a[:6] += rng.normal(0.0, [0.005, 0.005, 0.005, 0.03, 0.03, 0.03])
        try:
            obs, _ = env.step(a)
        except SimulationUnstable as e:  # reported by the collection, not written
            return {"failed": True, "seed": int(seed), "reason": str(e)}
        side.append(obs["side"])
        wrist.append(obs["wrist"])
        states.append(obs["state"])
        left -= 1
        reached = G.position_error(obs["state"][:3], target[:3]) < 0.015 and float(
            G.euler_orientation_error(obs["state"][3:6], target[3:6])
        ) < math.radians(5.0)
        if reached or left <= 0:
            target, left = random_target(rng), int(rng.integers(6, 16))
            speed, turn = rng.uniform(0.02, 0.06), rng.uniform(0.1, 0.3)
    return {
        "side": np.stack(side),
        "wrist": np.stack(wrist),
        "states": np.stack(states),
        "task": "move to random poses",
        "extra": dict(scene, seed=int(seed), steps=int(steps)),
    }


_WORKER_ENVS: dict = {}


def _worker(job: tuple) -> dict:
    return goal_free_episode(*job, env_cache=_WORKER_ENVS)


def _close_worker_envs() -> None:
    for env in _WORKER_ENVS.values():
        env.close()
    _WORKER_ENVS.clear()


def collect_goal_free(
    out, episodes: int, steps: int, image_size: int, seed: int = 0, workers: int = 1, progress: bool = True
) -> dict:
    """Collect ``episodes`` goal-free episodes into the LeRobot v3 dataset ``out`` at 4 FPS (resumes by seed).

    Episode ``i`` uses seed ``COLLECT_SEED_OFFSET + seed + i``; the episodes run and are written in
    :func:`collection_order`, whatever the number of workers. An episode that the simulator reports
    unstable is not written and is listed in the returned ``failed`` (a rerun retries it).
    """
    from tqdm import tqdm

    from duetwm.data.lerobot import LeRobotWriter

    writer = LeRobotWriter(out, fps=4.0, image_size=(image_size, image_size), robot_type="franka")
    extras = writer.episode_extras()
    other = sorted({int(e["steps"]) for e in extras if "steps" in e} - {int(steps)})
    if other:
        writer.close()
        raise DataError(
            f"{out}: holds goal-free episodes of {other} steps, this collection asks for {steps}; "
            "use another output directory or delete it"
        )
    done = {int(e["seed"]) for e in extras if "seed" in e}
    seeds = [COLLECT_SEED_OFFSET + seed + i for i in range(episodes)]
    jobs = [(s, steps, image_size) for s in collection_order([s for s in seeds if s not in done])]
    failed = []
    bar = tqdm(total=episodes, initial=episodes - len(jobs), desc="collect", unit="ep", disable=not progress)
    try:
        with ExitStack() as stack:
            if workers > 1 and len(jobs) > 1:
                pool = stack.enter_context(worker_pool(min(workers, len(jobs)), at_exit=_close_worker_envs))
                # one episode per task, so the workers share out a scene's episodes (one build each) and
                # no worker idles at the end; the ordered results fix the written order
                results = pool.map(_worker, jobs)
            else:
                results = (goal_free_episode(*j, env_cache=_WORKER_ENVS) for j in jobs)
            for ep in results:
                bar.update(1)
                if ep.get("failed"):
                    failed.append({"seed": ep["seed"], "reason": ep["reason"]})
                    continue
                writer.add_episode(ep["side"], ep["wrist"], ep["states"], None, task=ep["task"], extra=ep["extra"])
    finally:
        bar.close()
        writer.close()
        _close_worker_envs()
    return {"episodes": writer.num_episodes, "frames": writer.num_frames, "failed": failed, "root": str(out)}
