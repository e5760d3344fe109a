"""Simulator speed, control tracking and stability: ms per step (both cameras / no cameras / 15 Hz
recording), per reset and per goal image, how closely ``step(a)`` achieves ``apply_action(state, a)``,
and the instability rate (episodes that raised ``SimulationUnstable``) under random actions.

Tracking is measured for two action streams: the oracle's (straight moves, what a converged planner
sends) and a random walk of full-range steps around home (6 cm, up to 8.6 deg roll/pitch and 17 deg yaw
per step, in all directions; harder than planner output). Stability is measured over
``--unstable-episodes`` episodes of uniformly random full-range actions (every axis at up to its limit,
the gripper slammed open or shut at random), physics only, across reach / angled-reach / lift scenes.
Usage: ``MUJOCO_GL=egl python benchmarks/sim_speed.py [--image-size 224 --steps 30 --unstable-episodes 40
--json out.json]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from duetwm import geometry as G  # noqa: E402
from duetwm.sim.env import ACTION_LIMITS, SimulationUnstable, make_env  # noqa: E402
from duetwm.sim.oracle import oracle_action  # noqa: E402
from duetwm.sim.tasks import HOME_STATE  # noqa: E402


def walk_action(rng, s):
    """Random full-range translation, half-range rotation, kept in a box around home."""
    a = rng.uniform(-1, 1, 7) * ACTION_LIMITS * np.array([1, 1, 1, 0.25, 0.25, 0.5, 0])
    off = s[:3] - HOME_STATE[:3]
    a[:3] = np.where(np.abs(off) > np.array([0.15, 0.2, 0.15]), -np.sign(off) * np.abs(a[:3]), a[:3])
    if G.euler_orientation_error(s[3:6], HOME_STATE[3:6]) > 0.8:
        back = G.matrix_to_euler(G.euler_to_matrix(HOME_STATE[3:6]) @ G.euler_to_matrix(s[3:6]).T)
        a[3:6] = np.clip(0.5 * back, -ACTION_LIMITS[3:6], ACTION_LIMITS[3:6])
    return a


def timed(fn, n):
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1000.0


def tracking(env, policy, steps, seed):
    env.reset(seed)
    rng = np.random.default_rng(seed)
    pe, oe = [], []
    for _ in range(steps):
        s = env.state()
        a = env.clip_action(policy(env, rng, s))
        tgt = env.target_state(a)
        env.step(a)
        s1 = env.state()
        pe.append(float(G.position_error(s1[:3], tgt[:3])))
        oe.append(math.degrees(float(G.euler_orientation_error(s1[3:6], tgt[3:6]))))
    pe, oe = np.array(pe) * 1000, np.array(oe)
    return {
        "pos_mm_mean": pe.mean(),
        "pos_mm_p95": np.percentile(pe, 95),
        "pos_mm_max": pe.max(),
        "ori_deg_mean": oe.mean(),
        "ori_deg_p95": np.percentile(oe, 95),
        "ori_deg_max": oe.max(),
    }


STABILITY_TASKS = ("reach_butter", "lift_block_cw", "lift_cube_ccw", "angled_diag_cw")


def instability(episodes: int, steps: int = 40) -> dict:
    """Episodes (of ``steps`` uniformly random full-range actions) that raised ``SimulationUnstable``."""
    envs, unstable = {}, []
    t = time.perf_counter()
    for seed in range(episodes):
        task = STABILITY_TASKS[seed % len(STABILITY_TASKS)]
        if task not in envs:
            envs[task] = make_env(task, render=False)
        env, rng = envs[task], np.random.default_rng([seed, 0x5AB])
        env.reset(seed)
        try:
            for _ in range(steps):
                a = rng.uniform(-1, 1, 7) * ACTION_LIMITS
                a[6] = rng.choice([-1.0, 1.0]) if rng.random() < 0.3 else 0.0
                env.step(a)
        except SimulationUnstable as e:
            unstable.append({"task": task, "seed": seed, "step": e.step})
    for env in envs.values():
        env.close()
    return {
        "episodes": episodes,
        "steps_per_episode": steps,
        "unstable": len(unstable),
        "rate": len(unstable) / max(1, episodes),
        "unstable_runs": unstable,
        "seconds": time.perf_counter() - t,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="reach_milk")
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--unstable-episodes", type=int, default=40, help="random-action episodes for the instability rate")
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args()
    n = args.steps
    res: dict = {"task": args.task, "image_size": args.image_size}

    t = time.perf_counter()
    env = make_env(args.task, image_size=args.image_size, render=True, record=False)
    res["make_s"] = time.perf_counter() - t
    res["reset_ms"] = timed(lambda: env.reset(0), 5)
    rng = np.random.default_rng(0)
    env.reset(0)
    res["step_ms_two_cameras"] = timed(lambda: env.step(walk_action(rng, env.state())), n)
    res["render_ms_per_camera"] = timed(lambda: env.render_view("side"), n)
    res["goal_observation_ms"] = timed(env.goal_observation, 5)
    env.record = True
    env.reset(0)
    res["step_ms_two_cameras_record_15hz"] = timed(lambda: env.step(walk_action(rng, env.state())), n)
    env.close()

    env = make_env(args.task, render=False)
    env.reset(0)
    res["step_ms_no_cameras"] = timed(lambda: env.step(walk_action(rng, env.state())), n)
    res["reset_ms_no_cameras"] = timed(lambda: env.reset(0), 5)
    res["tracking_random_walk"] = tracking(env, lambda e, r, s: walk_action(r, s), 3 * n, seed=1)
    res["tracking_oracle"] = tracking(env, lambda e, r, s: oracle_action(e), 3 * n, seed=2)
    env.close()
    if args.unstable_episodes > 0:
        res["instability_random_actions"] = instability(args.unstable_episodes)

    res["ratio_step_cameras_vs_none"] = res["step_ms_two_cameras"] / res["step_ms_no_cameras"]
    print(f"task {args.task}, {args.image_size} px")
    for k, v in res.items():
        if isinstance(v, dict):
            print(f"  {k}: " + ", ".join(f"{a} {b:.2f}" if isinstance(b, float) else f"{a} {b}" for a, b in v.items()))
        elif isinstance(v, float):
            print(f"  {k}: {v:.2f}")
    res = json.loads(json.dumps(res, default=float))
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump(res, f, indent=2)
        os.replace(tmp, args.json)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
