"""``duet demo``: the whole pipeline on a CPU, offline: collect, encode, train, plan, measure.

Stages (each skipped when its output exists, so an interrupted demo resumes):

1. ``collect`` -> ``OUT/data``: scripted episodes on the reach tasks' own scene (the breakfast table,
   default background), recorded at the 4 FPS planning rate. Each episode starts at the home pose like
   an evaluation episode, moves towards one reach task's goal (10 tasks in turn) through a random
   waypoint at a random speed, then explores around the goal. The data thus covers the states the
   planner visits, which is what a tiny model trained for minutes can learn.
2. ``encode`` -> ``OUT/cache``: the frozen EfficientNet-Lite0 features of every frame (once).
3. ``train`` -> ``OUT/train/duet`` and ``OUT/train/wrist``: the ``demo-duet`` and ``demo-single-wrist``
   presets on the cached features.
4. ``eval`` -> ``OUT/eval/reach`` and ``OUT/eval/angled_reach``: both models (CEM with the presets'
   planner settings) plus the ``random`` and ``zero`` baselines on the reach suite and a short
   angled-reach run, with a shortened step budget (``max_steps``) to fit the CPU time.

``run_demo`` prints the tables and the artefact paths and writes ``OUT/summary.json`` (the final table
as JSON, stage timings). ``--quick`` shrinks every stage to a smoke test.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class DemoSize:
    """How big each stage is.

    Attributes:
        reach_tasks: reach tasks used for data and evaluation (``None``: the whole reach suite).
        episodes: collected episodes (spread over the reach tasks in turn).
        steps: 4 FPS steps per collected episode.
        duet_steps / wrist_steps: optimiser steps of the two models.
        eval_runs: runs per reach task.
        eval_max_steps: step budget of an evaluation episode (the tasks' own budget is 100).
        angled_tasks: angled-reach tasks of the short angled-reach run (0: skip it).
        angled_max_steps: its step budget.
        image_size: render size (the encoder's input size).
    """

    reach_tasks: tuple[str, ...] | None
    episodes: int
    steps: int
    duet_steps: int
    wrist_steps: int
    eval_runs: int
    eval_max_steps: int
    angled_tasks: int
    angled_max_steps: int
    image_size: int = 128


FULL = DemoSize(reach_tasks=None, episodes=40, steps=30, duet_steps=600, wrist_steps=600, eval_runs=1,
                eval_max_steps=40, angled_tasks=2, angled_max_steps=30)
QUICK = DemoSize(reach_tasks=("reach_apple", "reach_cup", "reach_butter"), episodes=6, steps=16, duet_steps=40,
                 wrist_steps=30, eval_runs=1, eval_max_steps=12, angled_tasks=1, angled_max_steps=8)


# ------------------------------------------------------------------------------------------ collect


def _script_targets(start: np.ndarray, goal: np.ndarray, rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """Waypoints of one episode: a random point between start and goal, the goal, then n around it."""
    from duetwm.sim import tasks as T

    mid = start + rng.uniform(0.3, 0.7) * (goal - start)
    mid[:3] += rng.uniform(-0.06, 0.06, 3)
    targets = [mid, goal.copy()]
    for _ in range(n):
        t = goal.copy()
        t[:3] += rng.uniform([-0.10, -0.10, -0.04], [0.10, 0.10, 0.12])
        targets.append(t)
        targets.append(goal.copy())
    for t in targets:
        t[:3] = np.clip(t[:3], T.WORKSPACE_LOW + 0.01, T.WORKSPACE_HIGH - 0.01)
        t[6] = 0.0
    return targets


def collect_reach_data(out: str | Path, tasks: list[str], episodes: int, steps: int, image_size: int = 128,
                       seed: int = 0, progress: bool = True) -> dict:
    """Collect ``episodes`` targeted reach episodes into the LeRobot v3 dataset ``out`` (resumes by seed).

    Episode ``i`` (seed ``seed + i``) runs on task ``tasks[i % len(tasks)]``: from home towards that
    task's goal (through a random waypoint, at 2-6 cm per step, with small rotation noise), then
    to random points around the goal and back. One frame per 0.25 s step (4 FPS), as planning sees it.
    Episode seeds are offset by 10^6 from the evaluation seeds, so no evaluation scene is in the data.
    """
    from tqdm import tqdm

    from duetwm import geometry as G
    from duetwm.data.lerobot import LeRobotWriter
    from duetwm.sim.env import make_env
    from duetwm.sim.oracle import move_towards

    writer = LeRobotWriter(out, fps=4.0, image_size=(image_size, image_size), robot_type="franka")
    done = {int(e["seed"]) for e in writer.episode_extras() if "seed" in e}
    todo = [i for i in range(episodes) if seed + i not in done]
    bar = tqdm(total=episodes, initial=episodes - len(todo), desc="collect", unit="ep", disable=not progress)
    envs: dict[str, object] = {}
    try:
        for task in tasks:  # one environment per task, used for all of its episodes
            mine = [i for i in todo if tasks[i % len(tasks)] == task]
            if not mine:
                continue
            env = make_env(task, image_size=image_size)
            envs[task] = env
            for i in mine:
                ep_seed = seed + i
                rng = np.random.default_rng([ep_seed, 0xDE30])
                obs = env.reset(ep_seed + 1_000_000)
                goal = env.goal_state
                targets = _script_targets(obs["state"], goal, rng, n=max(1, steps // 8))
                side, wrist, states = [obs["side"]], [obs["wrist"]], [obs["state"]]
                k = 0
                for _ in range(steps - 1):
                    s = obs["state"]
                    tgt = targets[min(k, len(targets) - 1)]
                    a = move_towards(s, tgt, max_pos=rng.uniform(0.02, 0.06), max_rot=0.1, gripper=0.0)
                    a[:6] += rng.normal(0.0, [0.004, 0.004, 0.004, 0.03, 0.03, 0.03])  # exploration noise
                    obs, _ = env.step(a)
                    side.append(obs["side"])
                    wrist.append(obs["wrist"])
                    states.append(obs["state"])
                    if G.position_error(obs["state"][:3], tgt[:3]) < 0.015:
                        k += 1
                writer.add_episode(np.stack(side), np.stack(wrist), np.stack(states), None,
                                   task=f"reach ({task})", extra={"seed": ep_seed, "task": task, "steps": steps})
                bar.update(1)
            env.close()
            envs.pop(task)
    finally:
        bar.close()
        for env in envs.values():
            env.close()
        writer.close()
    return {"episodes": writer.num_episodes, "frames": writer.num_frames, "root": str(out)}


# --------------------------------------------------------------------------------------------- stages


def _config(preset: str, data_dir: Path, steps: int):
    """A demo preset pointed at the collected data, with ``steps`` optimiser steps (schedule scaled)."""
    from duetwm.config import load_config

    warm = max(1, steps // 20)
    anneal = max(1, steps // 4)
    return load_config(preset, overrides={
        "data": {"sources": [{"format": "lerobot", "root": str(data_dir)}]},
        "train": {"steps": steps, "warmup_steps": warm, "anneal_steps": anneal,
                  "val_every": max(10, steps // 4), "ckpt_every": max(10, steps // 4), "log_every": max(5, steps // 20)},
    })


def _train_stage(preset: str, data_dir: Path, cache_dir: Path, run_dir: Path, steps: int, force: bool) -> dict:
    from duetwm.train.checkpoint import latest_checkpoint
    from duetwm.train.trainer import train

    summary_path = run_dir / "summary.json"
    if summary_path.is_file() and not force:
        s = json.loads(summary_path.read_text())
        if int(s.get("steps", -1)) >= steps:
            return {"skipped": True, **{k: s.get(k) for k in ("steps", "wall_s", "checkpoint")}}
    cfg = _config(preset, data_dir, steps)
    resume = latest_checkpoint(run_dir) is not None and not force
    s = train(cfg, run_dir, cache_dir=cache_dir, resume=resume, device="cpu")
    return {"skipped": False, "steps": s.get("steps"), "wall_s": s.get("wall_s"), "checkpoint": s.get("checkpoint"),
            "train_loss": s.get("train", {}).get("loss/total"), "val_loss": s.get("val", {}).get("loss")}


def run_demo(out: str | Path = "runs/demo", quick: bool = False, seed: int = 0, workers: int = 1,
             as_json: bool = False, force: bool = False) -> int:
    """Run (or resume) the demo; prints the final table (or JSON) and the artefacts; returns 0."""
    import shutil

    from duetwm.eval.runner import Entry, evaluate, suite_cases
    from duetwm.train.cache import encode_dataset

    size = QUICK if quick else FULL
    out = Path(out)
    if force and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    data_dir, cache_dir = out / "data", out / "cache"
    reach_cases = suite_cases("reach")
    if size.reach_tasks is not None:
        reach_cases = [c for c in reach_cases if c.task in size.reach_tasks]
    reach_tasks = [c.task for c in reach_cases]
    timings: dict[str, float] = {}
    log = (lambda *a: None) if as_json else print
    t_all = time.perf_counter()

    t0 = time.perf_counter()
    log(f"[demo] 1/4 collect {size.episodes} episodes x {size.steps} steps -> {data_dir}")
    collected = collect_reach_data(data_dir, reach_tasks, size.episodes, size.steps, size.image_size, seed,
                                   progress=not as_json)
    timings["collect_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    log(f"[demo] 2/4 encode features -> {cache_dir}")
    encode_dataset(_config("demo-duet", data_dir, size.duet_steps), cache_dir, device="cpu", progress=not as_json)
    timings["encode_s"] = time.perf_counter() - t0

    runs = {}
    for key, preset, steps in (("duet", "demo-duet", size.duet_steps), ("wrist", "demo-single-wrist", size.wrist_steps)):
        t0 = time.perf_counter()
        log(f"[demo] 3/4 train {preset} for {steps} steps -> {out / 'train' / key}")
        runs[key] = _train_stage(preset, data_dir, cache_dir, out / "train" / key, steps, force)
        timings[f"train_{key}_s"] = time.perf_counter() - t0

    from duetwm.train.checkpoint import load_world_model

    entries = []
    for key, name in (("duet", "DUET"), ("wrist", "Wrist single-view")):
        _, cfg = load_world_model(out / "train" / key, with_encoder=False)
        entries.append(Entry(name=name.replace(" ", "-"), planner="cem", checkpoints=[str(out / "train" / key)],
                             plan=cfg.plan, views=list(cfg.model.views), image_size=cfg.encoder.image_size))
    plan = entries[0].plan
    entries += [Entry("random", "random", plan=plan), Entry("zero", "zero", plan=plan)]

    t0 = time.perf_counter()
    log(f"[demo] 4/4 evaluate {len(entries)} entries on {len(reach_cases)} reach tasks x {size.eval_runs} run(s), "
        f"{size.eval_max_steps} steps each")
    reach = evaluate(entries, reach_cases, size.eval_runs, seed, out / "eval" / "reach", workers=workers,
                     title="reach (demo)", progress=not as_json, max_steps=size.eval_max_steps)
    timings["eval_reach_s"] = time.perf_counter() - t0
    angled = None
    if size.angled_tasks:
        t0 = time.perf_counter()
        cases = suite_cases("angled_reach")[: size.angled_tasks]
        angled = evaluate(entries, cases, 1, seed, out / "eval" / "angled_reach", workers=workers,
                          title="angled reach (demo)", progress=not as_json, max_steps=size.angled_max_steps)
        timings["eval_angled_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_all

    def table(res):
        return {n: {k: e["overall"][k] for k in ("runs", "sr", "fpe_mean", "fpe_std", "fae_mean", "fae_std")}
                for n, e in res["entries"].items()}

    reach_t = table(reach)
    duet_fpe = reach_t["DUET"]["fpe_mean"]
    summary = {
        "quick": quick, "size": asdict(size), "collected": collected, "train": runs, "timings": timings,
        "reach": reach_t, "angled_reach": table(angled) if angled else None,
        "duet_beats_random_fpe": bool(duet_fpe < reach_t["random"]["fpe_mean"]),
        "duet_beats_zero_fpe": bool(duet_fpe < reach_t["zero"]["fpe_mean"]),
        "artefacts": {"data": str(data_dir), "cache": str(cache_dir), "duet": str(out / "train" / "duet"),
                      "wrist": str(out / "train" / "wrist"), "reach": str(out / "eval" / "reach" / "results.md"),
                      "angled_reach": str(out / "eval" / "angled_reach" / "results.md") if angled else None},
    }
    from duetwm.core import write_json

    write_json(out / "summary.json", summary)
    if as_json:
        print(json.dumps({"reach": summary["reach"], "angled_reach": summary["angled_reach"],
                          "duet_beats_random_fpe": summary["duet_beats_random_fpe"],
                          "duet_beats_zero_fpe": summary["duet_beats_zero_fpe"], "timings": timings,
                          "summary": str(out / "summary.json")}, indent=1))
        return 0
    print((out / "eval" / "reach" / "results.md").read_text().split("\n### ")[0])
    if angled:
        print((out / "eval" / "angled_reach" / "results.md").read_text().split("\n### ")[0])
    mins = {k: f"{v / 60:.1f} min" for k, v in timings.items()}
    print(f"[demo] times: {mins}")
    verdict = "better" if summary["duet_beats_random_fpe"] and summary["duet_beats_zero_fpe"] else "NOT better"
    print(f"[demo] DUET FPE {duet_fpe:.1f} cm vs random {reach_t['random']['fpe_mean']:.1f} cm and zero "
          f"{reach_t['zero']['fpe_mean']:.1f} cm: {verdict} than both baselines"
          + ("" if not math.isnan(duet_fpe) else " (no runs)"))
    print("[demo] artefacts:\n" + "\n".join(f"  {k}: {v}" for k, v in summary["artefacts"].items() if v))
    print(f"  summary: {out / 'summary.json'}")
    return 0
