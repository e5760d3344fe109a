"""Scripted data collection: randomised scenes and motions recorded at DROID's 15 Hz into a LeRobot v3 dataset.

Every episode is defined by its seed alone: the seed picks the scene (background, layout, objects), the
home-relative start and a script of motion segments, so a killed collection resumes by skipping the
seeds already in the dataset (stored in each episode's ``extra``). Episodes are generated in worker
processes and written one after another by the parent through :class:`duetwm.data.LeRobotWriter`.

Motion segments (each a target pose reached with :func:`duetwm.sim.oracle.move_towards` at a random
speed, then a short random hold):

- ``random``: a random end-effector pose above the table (x/y across the workspace, z from 3 to 45 cm
  above the table, yaw +-70 deg, roll / pitch +-20 deg from pointing down), gripper randomly open/closed;
- ``approach``: above an object, then down to it (grasp height for free objects);
- ``grasp``: approach a free object with the matching yaw, close, lift 10-25 cm, move, put down, open;
- ``gripper``: open or close in place.
"""

from __future__ import annotations

import math
import os
from contextlib import ExitStack
from dataclasses import dataclass

import numpy as np

from duetwm import geometry as G
from duetwm.core import write_json
from duetwm.errors import ConfigError
from duetwm.workers import as_finished, worker_pool

SCENES = ("reach", "lift", "mixed")
LAYOUT_CHOICES = ("breakfast", "L1", "L2", "L3", "L4", "L5")


@dataclass(frozen=True)
class CollectConfig:
    """Settings of one collection.

    scene: "reach" (fixed objects), "lift" (a graspable object among fixed ones) or "mixed" (alternate);
    episodes: number of episodes; steps: 4 FPS steps per episode (0.25 s each; 15 Hz frames = 3.75x);
    image_size: square image side; seed: seed of episode 0 (episode i uses seed + i); workers: processes.
    """

    scene: str = "mixed"
    episodes: int = 10
    steps: int = 60
    image_size: int = 224
    seed: int = 0
    workers: int = 1

    def __post_init__(self):
        from duetwm.errors import check

        check(self.scene in SCENES, "collect.scene", self.scene, f"must be one of {SCENES}")
        check(isinstance(self.episodes, int) and self.episodes >= 1, "collect.episodes", self.episodes, "must be >= 1")
        check(
            isinstance(self.steps, int) and 4 <= self.steps <= 2000, "collect.steps", self.steps, "must be in [4, 2000]"
        )
        check(
            isinstance(self.image_size, int) and 16 <= self.image_size <= 1024,
            "collect.image_size",
            self.image_size,
            "must be in [16, 1024]",
        )
        check(isinstance(self.workers, int) and self.workers >= 1, "collect.workers", self.workers, "must be >= 1")


def scene_for_seed(scene: str, seed: int) -> dict:
    """The scene of episode ``seed``: ``{"task", "background", "layout", "kind"}`` (deterministic)."""
    from duetwm.sim.scene import BACKGROUNDS
    from duetwm.sim.tasks import TASKS

    rng = np.random.default_rng([int(seed), 0xC011])
    kind = scene if scene != "mixed" else ("reach" if seed % 2 == 0 else "lift")
    bg = sorted(BACKGROUNDS)[int(rng.integers(len(BACKGROUNDS)))]
    if kind == "reach":
        tasks = sorted(n for n, t in TASKS.items() if t.family in ("reach", "angled_reach"))
        layout = LAYOUT_CHOICES[int(rng.integers(len(LAYOUT_CHOICES)))]
    else:
        tasks = sorted(n for n, t in TASKS.items() if t.family == "lift")
        layout = ["lift", "L1", "L2", "L3", "L4", "L5"][int(rng.integers(6))]
    task = tasks[int(rng.integers(len(tasks)))]
    if layout == TASKS[task].layout:
        layout = None  # the task's own scene
    return {"task": task, "background": bg, "layout": None if layout == "lift" else layout, "kind": kind}


class _EnvCache:
    """A few environments per worker, keyed by scene (building one takes ~1-3 s)."""

    def __init__(self, image_size: int, render: bool = True, size: int = 3):
        self.image_size, self.render, self.size, self.envs = image_size, render, size, {}

    def get(self, task: str, background: str, layout: str | None):
        from duetwm.sim.env import make_env

        key = (task, background, layout)
        if key not in self.envs:
            if len(self.envs) >= self.size:
                old = next(iter(self.envs))
                self.envs.pop(old).close()
            self.envs[key] = make_env(
                task, image_size=self.image_size, background=background, layout=layout, render=self.render, record=True
            )
        env = self.envs.pop(key)
        self.envs[key] = env  # most recently used last
        return env


_CACHE: _EnvCache | None = None


def _random_pose(rng: np.random.Generator, home: np.ndarray) -> np.ndarray:
    from duetwm.sim import tasks as T

    p = rng.uniform([0.30, -0.35, T.TABLE_Z_BASE + 0.03], [0.72, 0.35, T.TABLE_Z_BASE + 0.45])
    d = np.array([rng.uniform(-0.35, 0.35), rng.uniform(-0.35, 0.35), rng.uniform(-1.2, 1.2)])
    r = (
        G.euler_to_matrix(np.array([0.0, 0.0, d[2]]))
        @ G.euler_to_matrix(np.array([d[0], d[1], 0.0]))
        @ G.euler_to_matrix(home[3:6])
    )
    return np.concatenate([p, G.matrix_to_euler(r), [0.0]])


def _script(env, rng: np.random.Generator) -> list[tuple[str, np.ndarray, float | None]]:
    """A list of (kind, target pose [7], dgripper or None) segments for this episode's scene."""
    from duetwm.sim import tasks as T
    from duetwm.sim.oracle import PREGRASP_HEIGHT

    home = T.HOME_STATE
    segs = []
    fixed = [s.name for s in env.objects if not s.free]
    free = [s.name for s in env.objects if s.free]
    for _ in range(12):
        u = rng.random()
        if free and u < 0.35:
            grasp = env._compute_goals()[0] if env.task.goal == "grasp" else None
            if grasp is not None:
                pre = grasp.copy()
                pre[2] += PREGRASP_HEIGHT
                lift = grasp.copy()
                lift[2] += rng.uniform(0.10, 0.25)
                lift[:2] += rng.uniform(-0.08, 0.08, 2)
                down = lift.copy()
                down[2] = grasp[2] + 0.01
                segs += [
                    ("grasp", pre, -1.0),
                    ("grasp", grasp, -1.0),
                    ("close", grasp, 1.0),
                    ("lift", lift, 0.0),
                    ("place", down, 0.0),
                    ("open", down, -1.0),
                    ("retreat", pre, -1.0),
                ]
                continue
        if fixed and u < 0.6:
            name = fixed[int(rng.integers(len(fixed)))]
            top = env.world_to_base(env.object_position(name))
            top[2] += env._scene.objects[name].top_offset[2]
            yaw = rng.uniform(-0.8, 0.8)
            r = G.euler_to_matrix(np.array([0.0, 0.0, yaw])) @ G.euler_to_matrix(home[3:6])
            above = np.concatenate([top + [0, 0, rng.uniform(0.06, 0.15)], G.matrix_to_euler(r), [0.0]])
            near = above.copy()
            near[2] = top[2] + rng.uniform(0.03, 0.05)
            segs += [("approach", above, None), ("approach", near, None), ("approach", above, None)]
            continue
        if u < 0.7:
            segs.append(("gripper", None, 1.0 if rng.random() < 0.5 else -1.0))
            continue
        segs.append(("random", _random_pose(rng, home), float(rng.choice([-1.0, 0.0, 1.0]))))
    return segs


def generate_episode(scene: str, seed: int, steps: int, image_size: int, render: bool = True) -> dict:
    """Run one scripted episode; returns frames / states at 15 Hz and its metadata (``extra``).

    ``render=False`` runs the same physics without images (no ``side`` / ``wrist``; tests, stability checks).
    An episode whose simulation became unstable (not expected: docs/benchmark.md) comes back as
    ``{"failed": True, "extra", "reason"}`` and is reported by :func:`collect`, not written.
    """
    from duetwm.sim.env import SimulationUnstable

    try:
        return _run_script(scene, seed, steps, image_size, render)
    except SimulationUnstable as e:
        return {"failed": True, "extra": dict(scene_for_seed(scene, seed), seed=int(seed)), "reason": str(e)}


def _run_script(scene: str, seed: int, steps: int, image_size: int, render: bool) -> dict:
    global _CACHE
    from duetwm.sim.oracle import move_towards

    info = scene_for_seed(scene, seed)
    if _CACHE is None or (_CACHE.image_size, _CACHE.render) != (image_size, render):
        close_cached_envs()
        _CACHE = _EnvCache(image_size, render)
    env = _CACHE.get(info["task"], info["background"], info["layout"])
    env.observe_images = False  # the 15 Hz recording renders what is written; skip per-step images
    rng = np.random.default_rng([int(seed), 0x5C12])
    env.reset(seed)
    segs = _script(env, rng)
    track = []
    free_target = next((o.name for o in env.objects if o.free), None)
    grasp_steps = 0
    n, si = 0, 0
    hold = 0
    while n < steps:
        kind, target, dg = segs[si % len(segs)]
        s = env.state()
        if target is None:  # gripper-only segment
            a = np.zeros(7)
            a[6] = dg
            done = True
        else:
            fast = rng.uniform(0.02, 0.06)
            a = move_towards(
                s, target, max_pos=fast, max_rot=rng.uniform(0.1, 0.3), gripper=dg if dg is not None else 0.0
            )
            a[:6] += rng.normal(0, [0.002, 0.002, 0.002, 0.01, 0.01, 0.01])  # small exploration noise
            pe, oe = np.linalg.norm(s[:3] - target[:3]), float(G.euler_orientation_error(s[3:6], target[3:6]))
            done = pe < 0.01 and oe < math.radians(3.0)
        if kind in ("close", "open"):
            hold += 1
            done = hold >= 3
        _, step_info = env.step(a)
        track.append(step_info["tracking_pos_error"])
        grasp_steps += int(bool(free_target) and env.is_holding(free_target))
        n += 1
        if done:
            hold = 0
            si += 1
    rec = env.pop_recording()
    extra = dict(
        info,
        seed=int(seed),
        steps=int(steps),
        rate_hz=15.0,
        tracking_pos_error_mean=float(np.mean(track)),
        tracking_pos_error_max=float(np.max(track)),
        holding_steps=int(grasp_steps),
    )
    return {
        **{v: rec[v] for v in env.views if v in rec},
        "states": rec["states"],
        "task": env.task.instruction,
        "extra": extra,
    }


def close_cached_envs() -> None:
    """Close this process's cached environments (GL contexts must go before the interpreter exits)."""
    global _CACHE
    if _CACHE is not None:
        for env in _CACHE.envs.values():
            env.close()
        _CACHE = None


def _worker(job: tuple) -> dict:
    return generate_episode(*job)


def collect(cfg: CollectConfig, out: str, progress: bool = True) -> dict:
    """Collect ``cfg.episodes`` episodes into the LeRobot v3 dataset ``out`` (resuming); returns a summary."""
    from tqdm import tqdm

    from duetwm.data.lerobot import LeRobotWriter
    from duetwm.sim.env import RECORD_HZ

    writer = LeRobotWriter(out, fps=RECORD_HZ, image_size=(cfg.image_size, cfg.image_size), robot_type="franka")
    extras = {int(e["seed"]): e for e in writer.episode_extras() if "seed" in e}
    done = set(extras)
    seeds = [cfg.seed + i for i in range(cfg.episodes) if cfg.seed + i not in done]
    jobs = [(cfg.scene, s, cfg.steps, cfg.image_size) for s in seeds]
    written, failed = [], []
    bar = tqdm(total=cfg.episodes, initial=cfg.episodes - len(jobs), desc="collect", unit="ep", disable=not progress)
    try:
        for s in range(cfg.seed, cfg.seed + cfg.episodes):  # a skipped episode must be the one asked for
            e, kind = extras.get(s), scene_for_seed(cfg.scene, s)["kind"]
            if e is not None and (e.get("steps", cfg.steps) != cfg.steps or e.get("kind", kind) != kind):
                raise ConfigError(
                    f"{out}: episode seed {s} was collected with steps={e.get('steps')}, "
                    f"kind={e.get('kind')!r}; resuming asks for steps={cfg.steps}, kind={kind!r} "
                    f"(use the same settings, another --seed range or a new --out)"
                )
        with ExitStack() as stack:
            if cfg.workers == 1 or len(jobs) <= 1:
                results = (generate_episode(*j) for j in jobs)
            else:
                pool = stack.enter_context(worker_pool(min(cfg.workers, len(jobs)), at_exit=close_cached_envs))
                results = as_finished(pool, _worker, jobs)
            for ep in results:
                if ep.get("failed"):
                    failed.append({"seed": ep["extra"]["seed"], "reason": ep["reason"]})  # retried by a rerun
                    bar.update(1)
                    continue
                extra = ep["extra"]
                idx = writer.add_episode(ep["side"], ep["wrist"], ep["states"], None, task=ep["task"], extra=extra)
                written.append(dict(extra, episode_index=idx, frames=int(len(ep["states"]))))
                bar.update(1)
    finally:
        bar.close()
        writer.close()
        close_cached_envs()
    summary = {
        "out": str(out),
        "scene": cfg.scene,
        "episodes_total": writer.num_episodes,
        "frames_total": writer.num_frames,
        "written_now": len(written),
        "skipped_done": cfg.episodes - len(jobs),
        "failed": failed,
        "fps": RECORD_HZ,
        "tracking_pos_error_mean": float(np.mean([w["tracking_pos_error_mean"] for w in written])) if written else None,
        "episodes": written,
    }
    write_json(os.path.join(str(out), "collect_summary.json"), summary)
    return summary
