"""Run planners on simulated task suites: every entry on every task with shared per-run seeds.

An *entry* is one row of the results table: a world model loaded from a run directory (planned
with CEM/MPPI), the independent dual-view baseline (two single-view runs joined with ``+``), or a
model-free baseline (``oracle``, ``random``, ``zero``).

Jobs are ``(entry, task, run)`` triples. Run ``r`` of task ``t`` uses the seed
``seed + 1000 * t + r`` both for the environment reset and for the planner's ``torch.Generator``,
so every entry meets the same initial scene and the same CEM noise. Each finished job writes
``OUT/runs/<entry>/<task>/run<r>.json`` atomically; existing files are skipped (resumable), and
``shard=(i, n)`` keeps every n-th job starting at i (cluster job arrays). After the jobs, all
per-run files found under ``OUT/runs`` for the requested entries and tasks are aggregated into
``OUT/results.json``, ``OUT/results.md`` (paper-style tables) and ``OUT/results.png``.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

from duetwm.config import from_dict
from duetwm.core import write_json, write_text
from duetwm.encoders.config import EncoderConfig
from duetwm.errors import ConfigError, DataError
from duetwm.eval import tables
from duetwm.eval.report import write_report
from duetwm.eval.tables import run_path
from duetwm.plan.config import PlanConfig
from duetwm.workers import as_finished, worker_pool

BASELINES = ("oracle", "random", "zero")
PLANNERS = ("cem", "cem-sim") + BASELINES  # cem: a learned world model; cem-sim: the simulator as one
ENV_CACHE_SIZE = 4  # environments kept per process
SEED_STRIDE = 1000


VIDEO_MODES = ("none", "first", "all")  # which runs of each task get an MP4 (`duet eval --video`)


@dataclass
class Entry:
    """One row of the results: ``planner`` ``cem`` with ``checkpoints``, ``cem-sim``, or a baseline.

    Attributes:
        name: row name (file-system safe).
        planner: ``cem`` (a learned model; uses ``plan.optimizer``), ``cem-sim`` (the same planner and
            cost with the simulator as a perfect predictor, :mod:`duetwm.eval.sim_model`), ``oracle``,
            ``random`` or ``zero``.
        checkpoints: run directories; two joined entries form the independent dual-view baseline.
        plan: planner settings (random uses its ``init_std`` / ``max_action``).
        views: the views the entry plans with (for the table's check marks).
        image_size: render size the entry's encoder wants (``None``: the environment's default).
        encoder: the frozen encoder of a ``cem-sim`` entry (``None`` for the others, whose encoder is
            the checkpoint's).
    """

    name: str
    planner: str
    checkpoints: list[str] = field(default_factory=list)
    plan: PlanConfig = field(default_factory=PlanConfig)
    views: list[str] = field(default_factory=list)
    image_size: int | None = None
    encoder: EncoderConfig | None = None

    def __post_init__(self):
        if self.planner not in PLANNERS:
            raise ConfigError(f"entry {self.name!r}: planner {self.planner!r} must be one of {list(PLANNERS)}")
        if self.planner == "cem-sim" and self.encoder is None:
            raise ConfigError(f"entry {self.name!r}: a cem-sim entry needs an encoder config")


def parse_shard(text: str | None) -> tuple[int, int]:
    """``"i/n"`` -> ``(i, n)`` with ``0 <= i < n``; ``None`` -> ``(0, 1)``."""
    if text is None:
        return 0, 1
    try:
        i, n = (int(p) for p in str(text).split("/"))
    except ValueError:
        raise ConfigError(f"--shard {text!r}: expected 'i/n' with integers, e.g. 0/4") from None
    if not (n >= 1 and 0 <= i < n):
        raise ConfigError(f"--shard {text!r}: need 0 <= i < n")
    return i, n


def run_seed(seed: int, task_index: int, run: int) -> int:
    """The shared seed of run ``run`` of the ``task_index``-th task of a suite."""
    return int(seed) + SEED_STRIDE * int(task_index) + int(run)


def suite_cases(suite: str) -> list:
    """The suite's cases (``duetwm.sim.tasks.EvalCase``: task + background / layout / camera perturbation)."""
    from duetwm.sim.tasks import get_suite

    return get_suite(suite)


def suite_tasks(suite: str) -> list[str]:
    """The suite's case names, in the suite's order."""
    return [c.name for c in suite_cases(suite)]


def case_of(task) -> dict:
    """``make_env`` keyword arguments of a case (an ``EvalCase``, or a plain task name)."""
    if isinstance(task, str):
        from duetwm.sim.tasks import EvalCase

        case = EvalCase.from_name(task)
        parts = {"background": case.background, "layout": case.layout, "camera_seed": case.camera_seed}
        return {"task": case.task, **{k: v for k, v in parts.items() if v is not None}}
    return {"task": task.task, "background": task.background, "layout": task.layout, "camera_seed": task.camera_seed}


def build_jobs(
    entries: list[Entry],
    tasks: list,
    runs: int,
    seed: int,
    shard: tuple[int, int] = (0, 1),
    task_indices: list[int] | None = None,
) -> list[dict]:
    """All ``(entry, task, run)`` jobs in a fixed order, then this shard's share of them.

    ``task_indices`` gives each task's index for its seeds (default: its position in ``tasks``), so
    that a subset of a suite replays the very runs of the whole suite."""
    if task_indices is None:
        task_indices = list(range(len(tasks)))
    if len(task_indices) != len(tasks):
        raise ConfigError(f"task_indices has {len(task_indices)} entries for {len(tasks)} tasks")
    jobs = []
    for e in entries:
        for t_idx, task in zip(task_indices, tasks):
            name = task if isinstance(task, str) else task.name
            for r in range(runs):
                jobs.append(
                    {
                        "entry": e.name,
                        "task": name,
                        "case": case_of(task),
                        "task_index": t_idx,
                        "run": r,
                        "seed": run_seed(seed, t_idx, r),
                    }
                )
    i, n = shard
    return jobs[i::n]


# ------------------------------------------------------------------ per-process caches (worker side)

_MODELS: dict[str, object] = {}
_ENVS: dict[tuple, object] = {}


def load_entry_model(entry: Entry, device: str = "cpu"):
    """The entry's world model on ``device`` (cached per process): one run, or two single-view runs joined
    (``join_single_view``)."""
    if entry.name in _MODELS:
        return _MODELS[entry.name]
    from duetwm.train.checkpoint import load_world_model

    models = [load_world_model(c, device=device, with_encoder=True)[0] for c in entry.checkpoints]
    if len(models) == 1:
        model = models[0]
    else:
        from duetwm.models.world_model import join_single_view

        by_view = {}
        for c, m in zip(entry.checkpoints, models):
            if len(m.views) != 1:
                raise ConfigError(
                    f"--checkpoint {'+'.join(entry.checkpoints)}: {c} is not a single-view model "
                    f"(views {m.views}); '+' joins single-view runs into the independent baseline"
                )
            if m.views[0] in by_view:
                raise ConfigError(
                    f"--checkpoint {'+'.join(entry.checkpoints)}: two {m.views[0]!r} models; the "
                    f"independent baseline joins one side and one wrist run"
                )
            by_view[m.views[0]] = m
        model = join_single_view(by_view)
    model.eval()
    _MODELS[entry.name] = model
    return model


def get_env(case: dict, image_size: int | None, render: bool = True):
    """The case's environment (cached per process; episodes differ by reset seed).

    Tasks with the same objects in the same scene (the ten reach tasks, say) share one environment:
    ``DuetEnv.set_task`` switches it, and ``reset`` puts the physics back to the task's seeded start, so an
    episode is the same as in a fresh environment (a test checks this) without rebuilding the scene and
    its renderer for every task (about 1.2 s each). Model-free baselines run with ``render=False`` (they
    never look at images, and rendering is most of a step's time on a CPU).
    """
    from duetwm.sim import tasks as T

    scene = {k: v for k, v in case.items() if k != "task" and v is not None}
    objects = T.with_layout(T.get_task(case["task"]), scene.get("layout"))
    key = (objects, tuple(sorted(scene.items())), image_size, render)
    if key not in _ENVS:
        from duetwm.sim.env import make_env

        while len(_ENVS) >= ENV_CACHE_SIZE:  # bound memory: close the least recently used one
            old = next(iter(_ENVS))
            env = _ENVS.pop(old)
            env.close()
        _ENVS[key] = make_env(
            case["task"], render=render, **scene, **({"image_size": image_size} if image_size else {})
        )
    env = _ENVS.pop(key)
    _ENVS[key] = env  # most recently used last
    if env.task.name != case["task"]:
        env.set_task(case["task"])
    return env


def make_policy(entry: Entry, seed: int, env, device: str = "cpu"):
    """The policy an entry runs with for one episode (learned models and encoders on ``device``)."""
    from duetwm.plan import mpc

    if entry.planner == "zero":
        return mpc.ZeroPolicy()
    if entry.planner == "random":
        return mpc.RandomPolicy(entry.plan, seed=seed)
    if entry.planner == "oracle":
        return mpc.CallablePolicy(oracle_fn(env), name="oracle")
    if entry.planner == "cem-sim":
        from duetwm.eval.sim_model import SimulatorWorldModel

        policy = mpc.PlannerPolicy(SimulatorWorldModel(env, load_entry_encoder(entry, device)), entry.plan, seed=seed)
        policy.name = "cem-sim"
        return policy
    return mpc.PlannerPolicy(load_entry_model(entry, device), entry.plan, seed=seed)


def load_entry_encoder(entry: Entry, device: str = "cpu"):
    """The frozen encoder of a ``cem-sim`` entry on ``device`` (cached per process)."""
    key = ("encoder", entry.name)
    if key not in _MODELS:
        from duetwm.encoders.build import build_encoder

        _MODELS[key] = build_encoder(entry.encoder, device=device)
    return _MODELS[key]


def oracle_fn(env):
    """``(obs, goal_obs) -> action``: the simulator's scripted controller (it reads the true goal from ``env``)."""
    from duetwm.sim.oracle import oracle_action

    return lambda obs, goal: oracle_action(env)


def run_job(
    entry: Entry,
    job: dict,
    out: Path,
    video: str = "none",
    max_steps: int | None = None,
    stop_on_success: bool = False,
    device: str = "cpu",
) -> dict:
    """Run one episode and write its per-run JSON (and, per ``video``, its MP4); returns the record (without
    the per-step log)."""
    import torch

    from duetwm.plan.mpc import run_episode

    torch.set_num_threads(max(1, torch.get_num_threads()))
    record = video == "all" or (video == "first" and job["run"] == 0)
    env = get_env(job["case"], entry.image_size, render=entry.planner in ("cem", "cem-sim") or record)
    policy = make_policy(entry, job["seed"], env, device)
    path = run_path(out, entry.name, job["task"], job["run"])
    vid = path.with_suffix(".mp4") if record else None
    rec = run_episode(env, policy, job["seed"], max_steps=max_steps, video=vid, stop_on_success=stop_on_success)
    rec.update({"entry": entry.name, "task": job["task"], "run": job["run"], "views": entry.views})
    write_json(path, rec, indent=1)
    return {k: v for k, v in rec.items() if k != "log"}


def _worker(args):
    entry, job, out, video, threads, max_steps, stop, device = args
    import torch

    torch.set_num_threads(threads)
    return run_job(entry, job, out, video, max_steps, stop, device)


def evaluate(
    entries: list[Entry],
    tasks: list[str],
    runs: int,
    seed: int,
    out: str | Path,
    shard: tuple[int, int] = (0, 1),
    workers: int = 1,
    video: str = "none",
    title: str = "",
    progress: bool = True,
    max_steps: int | None = None,
    stop_on_success: bool = False,
    device: str = "cpu",
    task_indices: list[int] | None = None,
) -> dict:
    """Run the (remaining) jobs of this shard, then aggregate everything finished into results files.

    ``device`` is where world models and encoders run (``cuda``, ``cuda:1``, ``cpu``); results do not
    depend on it beyond rounding (CEM samples are drawn on the CPU from the per-run seed). ``video``:
    ``none``, ``first`` (an MP4 of run 0 of each task and entry) or ``all`` (of every run).
    ``task_indices``: each task's index for its seeds (:func:`build_jobs`).
    """
    if video not in VIDEO_MODES:
        raise ConfigError(f"video {video!r}: must be one of {list(VIDEO_MODES)}")
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if len({e.name for e in entries}) != len(entries):
        raise ConfigError(f"entry names must be unique: {[e.name for e in entries]}")
    by_name = {e.name: e for e in entries}
    names = [t if isinstance(t, str) else t.name for t in tasks]
    jobs = build_jobs(entries, tasks, runs, seed, shard, task_indices)
    todo = [j for j in jobs if not run_path(out, j["entry"], j["task"], j["run"]).is_file()]
    config = {
        # each entry keeps the tasks and runs it was asked for, so that a later call into the same --out
        # (another --name) can still aggregate it
        "entries": [{**_entry_dict(e), "tasks": names, "runs": runs} for e in entries],
        "tasks": names,
        "runs": runs,
        "seed": seed,
        **({"task_indices": list(task_indices)} if task_indices is not None else {}),
        "shard": list(shard),
        "max_steps": max_steps,
        "stop_on_success": stop_on_success,
    }
    saved = record_eval_config(out, config)["entries"]
    bar = tqdm(total=len(todo), desc="eval", disable=not progress)
    if workers <= 1 or len(todo) <= 1:
        for j in todo:
            rec = run_job(by_name[j["entry"]], j, out, video, max_steps, stop_on_success, device)
            bar.set_postfix_str(f"{j['entry']}/{j['task']} {'ok' if rec['success'] else 'fail'}")
            bar.update(1)
    else:
        threads = max(1, (os.cpu_count() or 1) // workers)
        args = [(by_name[j["entry"]], j, out, video, threads, max_steps, stop_on_success, device) for j in todo]
        with worker_pool(workers) as pool:
            for _ in as_finished(pool, _worker, args):
                bar.update(1)
    bar.close()
    # the table holds every entry evaluated into ``out``: this call's, and earlier calls' over their own
    # tasks and runs (entries saved before they recorded them cannot be aggregated and are left out)
    earlier = [d for d in saved if d["name"] not in by_name and "tasks" in d and "runs" in d]
    if not earlier:
        return write_results(out, entries, names, runs, title=title)
    rows, asked = entries + [_saved_entry(d) for d in earlier], {d["name"]: d for d in saved}
    tasks_of = {e.name: asked[e.name]["tasks"] for e in rows}  # this call's entries were saved with its own
    return write_results(out, rows, tasks_of, {e.name: asked[e.name]["runs"] for e in rows}, title=title)


def record_eval_config(out: Path, config: dict) -> dict:
    """Check ``config`` against ``out/eval_config.json`` and merge its entries in, under a file lock.

    Shards started at the same moment each read, merge and write the file; the lock
    (``out/.eval_config.json.lock``) makes that one step, so no shard's entries drop out.
    Returns the config as written.
    """
    from filelock import FileLock

    path = out / "eval_config.json"
    with FileLock(str(out / ".eval_config.json.lock"), timeout=600):
        merged = {**config, "entries": _check_resume(path, json.loads(json.dumps(config)))}
        write_json(path, merged, indent=1)
    return merged


def _check_resume(path: Path, config: dict) -> list[dict]:
    """Refuse to resume into ``path``'s results directory with settings that differ from its finished runs.

    Skipped runs were produced with the saved settings, so mixing them with new ones would silently
    aggregate different experiments. Returns the saved entries merged with the new ones.
    """
    if not path.is_file():
        return config["entries"]
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DataError(f"{path} is not valid JSON ({e}); delete it or use a new --out") from None
    for key in ("seed", "max_steps", "stop_on_success"):
        if key in old and old[key] != config[key]:
            raise ConfigError(
                f"{path.parent}: resuming with {key}={config[key]!r}, but its finished runs used "
                f"{key}={old[key]!r}; use a new --out or the same settings"
            )
    old_index, new_index = _seed_indices(old), _seed_indices(config)
    moved = [t for t in new_index if t in old_index and old_index[t] != new_index[t]]
    if moved:
        raise ConfigError(
            f"{path.parent}: task(s) {moved} resume with other seeds than their finished runs (a --tasks subset "
            "written before subsets kept the suite's seeds); use a new --out"
        )
    saved = {e["name"]: e for e in old.get("entries", [])}
    for e in config["entries"]:
        o = saved.get(e["name"])
        if o is not None and "plan" in o:
            o = {**o, "plan": _with_plan_defaults(o["plan"])}
        for key in ("planner", "plan", "image_size"):
            if o is not None and o.get(key) != e[key]:
                raise ConfigError(
                    f"{path.parent}: entry {e['name']!r} resumes with a different {key} than its "
                    f"finished runs; use a new --out, another --name, or the same settings"
                )
    saved.update({e["name"]: e for e in config["entries"]})
    return list(saved.values())


def _seed_indices(config: dict) -> dict[str, int]:
    """Task name -> the index its seeds are drawn with (``task_indices``, else its position)."""
    tasks = config.get("tasks", [])
    return dict(zip(tasks, config.get("task_indices") or range(len(tasks))))


def _with_plan_defaults(plan: dict) -> dict:
    """A saved plan with the fields added since it was written set to their defaults (which reproduce the
    behaviour of the code that wrote it), so that adding a plan option does not block resuming."""
    return {**json.loads(json.dumps(asdict(PlanConfig()))), **plan}


def _saved_entry(d: dict) -> Entry:
    """The table row of an entry saved in ``eval_config.json`` (name, planner, views; a cem-sim entry's
    encoder, which it cannot be built without)."""
    enc = d.get("encoder")
    return Entry(
        name=d["name"],
        planner=d["planner"],
        views=d.get("views", []),
        encoder=from_dict(EncoderConfig, enc, "encoder") if enc else None,
    )


def _entry_dict(e: Entry) -> dict:
    d = asdict(e)
    d["plan"] = asdict(e.plan)
    if e.encoder is None:
        d.pop("encoder")  # entries without one keep the settings key set of earlier runs
    return d


def load_records(out: Path, entry: str, tasks: list[str], runs: int) -> list[dict]:
    """The finished per-run records of one entry (corrupt files are an error naming the file)."""
    recs = []
    for task in tasks:
        for r in range(runs):
            p = run_path(out, entry, task, r)
            if not p.is_file():
                continue
            try:
                rec = json.loads(p.read_text())
            except json.JSONDecodeError as e:
                raise DataError(f"per-run result {p} is not valid JSON ({e}); delete it to re-run") from None
            rec.pop("log", None)
            recs.append(rec)
    return recs


def write_results(
    out: Path,
    entries: list[Entry],
    tasks: list[str] | dict[str, list[str]],
    runs: int | dict[str, int],
    title: str = "",
) -> dict:
    """Aggregate per-run files into ``results.json`` / ``results.md`` / ``results.png``.

    ``runs`` is runs per task for every entry, or ``{entry: runs}`` where entries ran different counts
    (the study's ``cem-sim`` row); ``tasks`` likewise the tasks of every entry, or ``{entry: tasks}``
    (entries of separate ``duet eval`` calls into one directory).
    """
    out = Path(out)
    per_entry = runs if isinstance(runs, dict) else {e.name: runs for e in entries}
    tasks_of = tasks if isinstance(tasks, dict) else {e.name: tasks for e in entries}
    recs = {e.name: load_records(out, e.name, tasks_of[e.name], per_entry[e.name]) for e in entries}
    meta = {e.name: {"views": e.views, "kind": e.planner} for e in entries}
    results = tables.aggregate(recs, meta)
    expected = {e.name: len(tasks_of[e.name]) * per_entry[e.name] for e in entries}
    results.update(
        {
            "tasks": tasks,
            "runs_per_task": runs,
            "expected_runs_per_entry": expected if isinstance(runs, dict) else len(tasks) * runs,
            "complete": all(len(recs[name]) == expected[name] for name in recs),
        }
    )
    write_json(out / "results.json", results, indent=1)
    md = tables.markdown_tables(results, title=title)
    if not results["complete"]:
        md = f"_Incomplete: {sum(len(r) for r in recs.values())} of {sum(expected.values())} runs finished._\n\n" + md
    write_text(out / "results.md", md)
    tables.plot(results, out / "results.png", title=title)
    write_report(out, results, title=title)
    return results
