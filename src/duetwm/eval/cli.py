"""``duet eval`` (planners on task suites -> paper-style tables), ``duet study`` (the paper's comparison) and
``duet demo`` (its ``demo`` preset, the CPU end-to-end run)."""

from __future__ import annotations

import json
from pathlib import Path

from duetwm.config import add_command, add_set_argument

SUITES = ("reach", "angled_reach", "lift", "shifts", "camera")
# The paper's runs per case: reach 10 tasks x 10, angled reach 4 x 10, lift 4 x 10, shifts 100 cases x 1,
# camera 30 perturbations x 1 (the default of --runs).
PAPER_RUNS = {"reach": 10, "angled_reach": 10, "lift": 10, "shifts": 1, "camera": 1}


def add_parser(subparsers) -> None:
    p = add_command(
        subparsers,
        "eval",
        _eval_main,
        help="evaluate world models / baselines on a simulated task suite",
        description="Run every entry (model or baseline) on every task of a suite with shared per-run seeds; "
        "writes per-run JSON, results.json, results.md (paper-style tables) and results.png. "
        "Resumable: finished runs are skipped.",
    )
    p.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        metavar="RUN",
        help="run directory or checkpoint of a world model (repeatable); join two single-view runs "
        "with '+' for the independent dual-view baseline (SIDE_RUN+WRIST_RUN)",
    )
    p.add_argument("--name", action="append", default=[], help="row name for each --checkpoint, in order")
    p.add_argument(
        "--planner",
        action="append",
        default=[],
        choices=("cem", "cem-sim", "oracle", "random", "zero"),
        help="cem plans with each checkpoint; cem-sim plans with the simulator as a perfect predictor "
        "(the first checkpoint's encoder, or EfficientNet-Lite0 at --image-size); "
        "oracle/random/zero are model-free baselines "
        "(repeatable; default: cem if checkpoints are given)",
    )
    p.add_argument("--suite", required=True, choices=SUITES)
    p.add_argument(
        "--tasks",
        default=None,
        help="comma-separated subset of the suite's tasks (each keeps its seeds from the whole suite)",
    )
    p.add_argument(
        "--runs",
        type=int,
        default=None,
        help="runs per case (default: the paper's count, " + ", ".join(f"{k} {v}" for k, v in PAPER_RUNS.items()) + ")",
    )
    p.add_argument("--seed", type=int, default=0, help="base seed; run r of task t uses seed + 1000 t + r")
    p.add_argument("--out", required=True, help="results directory")
    p.add_argument(
        "--plan",
        default=None,
        help="planner preset (paper-sim, paper-hardware, cpu) or YAML file "
        "with a 'plan' section; default: each checkpoint's own plan config",
    )
    for name, tp in (
        ("samples", int),
        ("topk", int),
        ("iterations", int),
        ("horizon", int),
        ("execute", int),
        ("temperature", float),
    ):
        p.add_argument(f"--{name}", type=tp, default=None, help=f"override plan.{name}")
    p.add_argument("--optimizer", choices=("cem", "mppi"), default=None, help="override plan.optimizer")
    add_set_argument(p, "plan.samples=64 --set plan.warm_start=false")
    p.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="override the tasks' step budget (--plan paper-hardware: 15, the paper's hardware budget)",
    )
    p.add_argument(
        "--device", default="cpu", help="where world models and encoders run: cpu, cuda, cuda:N (default cpu)"
    )
    p.add_argument(
        "--stop-on-success",
        action="store_true",
        help="end an episode at its first success (default: run the whole budget, as the paper)",
    )
    p.add_argument("--image-size", type=int, default=None, help="render size for model-free baselines")
    p.add_argument("--shard", default=None, help="i/n: run only every n-th job starting at i (job arrays)")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="parallel episode processes on this machine (default: the usable CPU cores, at most 8, as duet study)",
    )
    p.add_argument(
        "--video",
        nargs="?",
        const="first",
        default="none",
        choices=("all", "first", "none"),
        help="write MP4s (side | wrist | goal) of every run (all), of run 0 of each task (first; also plain "
        "--video) or of none (default)",
    )
    p.add_argument("--json", action="store_true", help="print results.json's entries to stdout")

    st = add_command(
        subparsers,
        "study",
        _study_main,
        help="the paper's comparison as one resumable job: collect, encode, train, evaluate, tables",
        description="Collect goal-free data, cache features, train every entry of the preset (DUET, no "
        "cross-attention, single side, single wrist; the independent dual-view baseline joins the "
        "two single-view runs), evaluate them with cem-sim, random, zero and oracle on every suite "
        "with shared per-run seeds, and write study.md / study.json (SR with 95%% Wilson intervals, "
        "FPE/FAE, paired per-seed tests). Every stage resumes.",
    )
    st.add_argument("--preset", required=True, help="demo, cpu or paper (duetwm.eval.study.PRESETS)")
    _study_args(st, default_out=None)
    st.add_argument("--shard", default=None, help="i/n: evaluate only every n-th job starting at i (job arrays)")

    d = add_command(
        subparsers,
        "demo",
        _demo_main,
        help="end-to-end CPU demo: the `demo` study preset (collect, encode, train DUET + wrist, evaluate)",
        description="On a fresh machine without a GPU: `duet study --preset demo`. Collect goal-free simulated "
        "data, cache features, train a small DUET model and a single-view wrist baseline, evaluate "
        "them with random and zero baselines on the reach suite and a short angled-reach run. "
        "Stages resume.",
    )
    _study_args(d, default_out="runs/demo")
    d.set_defaults(preset="demo", shard=None)


def _study_args(p, default_out: str | None) -> None:
    p.add_argument(
        "--out",
        required=default_out is None,
        default=default_out,
        help="study directory" + (f" (default {default_out})" if default_out else ""),
    )
    p.add_argument("--quick", action="store_true", help="smoke test of the same stages (minutes)")
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="moves every evaluation seed (seed + 1000 t + r); seeds at least the run count apart meet disjoint "
        "scenes; data and models are reused and another seed writes OUT/seed-S/",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="parallel processes for collection and evaluation (default: the usable CPU cores, at most 8)",
    )
    p.add_argument(
        "--device",
        default=None,
        help="where encoding, training and the learned models' planning run: cpu, cuda, cuda:N "
        "(default: cuda where available, else cpu)",
    )
    p.add_argument(
        "--suites",
        default=None,
        metavar="A,B",
        help="evaluate only these suites of the preset (e.g. reach,angled_reach); the same command without "
        "it later adds the others",
    )
    p.add_argument(
        "--entries",
        default=None,
        metavar="A,B",
        help="train and evaluate only these rows of the preset (e.g. DUET,side; the names of its tables); the "
        "same command without it later adds the others",
    )
    p.add_argument(
        "--train-seeds",
        default=None,
        metavar="0,1,2",
        help="train every learned entry once per seed (seed 0: the preset's own run; the others under "
        "OUT/set-train.seed-K/), evaluate each on the same scenes, and pool them into OUT/train-seeds-0_1_2/",
    )
    p.add_argument("--json", action="store_true", help="print only the final tables as one JSON object")
    p.add_argument("--force", action="store_true", help="delete --out and redo every stage")
    # model.* / train.* go to every entry's model config; such models train apart, under OUT/set-KEY-VALUE.../;
    # plan.* go to every entry's evaluation, whose tables then land in OUT/plan-KEY-VALUE.../
    add_set_argument(
        p,
        example="train.lr=3e-4 (models trained under OUT/set-...) --set plan.select=best (every search, OUT/plan-...)",
    )


def _plan_config(args, base):
    """The planner config: ``--plan`` preset/YAML (or ``base``), then the command-line overrides."""
    from dataclasses import replace

    from duetwm.config import load_config, plan_preset, plan_presets
    from duetwm.plan.config import PlanConfig

    if args.plan is None:
        cfg = base if base is not None else PlanConfig()
    elif args.plan in plan_presets():
        cfg = plan_preset(args.plan)
    else:
        cfg = load_config(args.plan).plan
    over = {
        k: getattr(args, k)
        for k in ("samples", "topk", "iterations", "horizon", "execute", "temperature", "optimizer")
        if getattr(args, k) is not None
    }
    if "samples" in over and "topk" not in over:
        over["topk"] = min(cfg.topk, over["samples"])
    if "horizon" in over and "execute" not in over:
        over["execute"] = min(cfg.execute, over["horizon"])
    cfg = replace(cfg, **over) if over else cfg
    return _set_plan(cfg, args.overrides)


def _set_plan(cfg, items: list[str]):
    """``cfg`` with the ``--set plan.KEY=VALUE`` overrides (duet eval plans; other sections are refused)."""
    from duetwm.config import from_dict, merge, parse_overrides, to_dict
    from duetwm.errors import ConfigError
    from duetwm.plan.config import PlanConfig

    over = parse_overrides(items)
    other = sorted(set(over) - {"plan"})
    if other:
        raise ConfigError(f"duet eval --set takes plan.* keys only (got {other}; the model comes from --checkpoint)")
    return from_dict(PlanConfig, merge(to_dict(cfg), over["plan"]), "plan") if over else cfg


def build_entries(args) -> list:
    """Entries from ``--checkpoint`` / ``--name`` / ``--planner``."""
    import re
    from dataclasses import replace

    from duetwm.errors import ConfigError
    from duetwm.eval.runner import Entry
    from duetwm.train.checkpoint import load_world_model

    planners = list(dict.fromkeys(args.planner or (["cem"] if args.checkpoint else [])))
    if not planners:
        raise ConfigError("duet eval needs --checkpoint RUN (planner cem) or --planner cem-sim|oracle|random|zero")
    if "cem" in planners and not args.checkpoint:
        raise ConfigError("--planner cem needs at least one --checkpoint")
    if args.checkpoint and "cem" not in planners:
        raise ConfigError("--checkpoint given but --planner does not include cem")
    if args.name and len(args.name) != len(args.checkpoint):
        raise ConfigError(f"--name given {len(args.name)} times for {len(args.checkpoint)} --checkpoint(s)")
    entries = []
    first_plan, first_encoder = None, None
    if "cem" in planners:
        for i, spec in enumerate(args.checkpoint):
            paths = spec.split("+")
            cfgs = [load_world_model(p, device="cpu", with_encoder=False)[1] for p in paths]
            views = sorted({v for c in cfgs for v in c.model.views}, key=("side", "wrist").index)
            name = (
                args.name[i]
                if args.name
                else ("independent-" + "-".join(c.name for c in cfgs) if len(cfgs) > 1 else cfgs[0].name)
            )
            name = re.sub(r"[^A-Za-z0-9_.+-]", "_", name)
            plan = _plan_config(args, cfgs[0].plan)
            first_plan = first_plan or plan
            first_encoder = first_encoder or cfgs[0].encoder
            entries.append(
                Entry(
                    name=name,
                    planner="cem",
                    checkpoints=paths,
                    plan=plan,
                    views=views,
                    image_size=cfgs[0].encoder.image_size,
                )
            )
    for b in planners:
        if b == "cem":
            continue
        size = args.image_size or (entries[0].image_size if entries else None)
        encoder = None
        if b == "cem-sim":
            from duetwm.encoders.config import EncoderConfig

            size = size or 128
            encoder = replace(first_encoder, image_size=size) if first_encoder else EncoderConfig(image_size=size)
        entries.append(
            Entry(
                name=b,
                planner=b,
                plan=first_plan or _plan_config(args, None),
                views=["side", "wrist"] if b == "cem-sim" else [],
                image_size=size,
                encoder=encoder,
            )
        )
    return entries


def _eval_main(args) -> int:
    from duetwm.config import PLAN_PRESET_EPISODE_STEPS
    from duetwm.errors import ConfigError
    from duetwm.eval.runner import evaluate, parse_shard, suite_tasks

    if args.runs is None:
        args.runs = PAPER_RUNS[args.suite]
    if args.runs < 1:
        raise ConfigError(f"--runs {args.runs}: must be >= 1")
    if args.max_steps is None and args.plan in PLAN_PRESET_EPISODE_STEPS:
        args.max_steps = PLAN_PRESET_EPISODE_STEPS[args.plan]
    _check_device(args.device)
    if args.workers is None:
        from duetwm.eval.study import default_workers

        args.workers = default_workers()
    if args.workers < 1:
        raise ConfigError(f"--workers {args.workers}: must be >= 1")
    if args.max_steps is not None and args.max_steps < 1:
        raise ConfigError(f"--max-steps {args.max_steps}: must be >= 1")
    tasks = suite_tasks(args.suite)  # case names; runner.case_of parses them back
    task_indices = None
    if args.tasks:
        wanted = [t.strip() for t in args.tasks.split(",") if t.strip()]
        unknown = [t for t in wanted if t not in tasks]
        if unknown:
            raise ConfigError(f"--tasks: {unknown} not in suite {args.suite!r} (tasks: {tasks})")
        task_indices = [tasks.index(t) for t in wanted]  # the suite's seeds: a subset replays its runs
        tasks = wanted
    entries = build_entries(args)
    results = evaluate(
        entries,
        tasks,
        args.runs,
        args.seed,
        args.out,
        shard=parse_shard(args.shard),
        workers=args.workers,
        video=args.video,
        title=f"{args.suite} suite",
        max_steps=args.max_steps,
        stop_on_success=args.stop_on_success,
        device=args.device,
        task_indices=task_indices,
    )
    out = Path(args.out)
    if args.json:
        print(json.dumps(results["entries"], indent=1))
    else:
        print((out / "results.md").read_text())
        print(f"results: {out / 'results.json'}, {out / 'results.md'}, {out / 'results.png'}")
    return 0


def _check_device(device: str) -> None:
    """A torch device string that this machine has (``cuda`` without a GPU is refused up front)."""
    import torch

    from duetwm.errors import ConfigError

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise ConfigError(f"--device {device!r}: not a torch device (cpu, cuda, cuda:N)") from None
    if dev.type == "cuda" and (
        not torch.cuda.is_available() or (dev.index is not None and dev.index >= torch.cuda.device_count())
    ):
        raise ConfigError(f"--device {device!r}: no such CUDA device here " f"({torch.cuda.device_count()} visible)")


def _study_main(args) -> int:
    from duetwm.config import parse_overrides
    from duetwm.errors import ConfigError
    from duetwm.eval.runner import parse_shard
    from duetwm.eval.study import run_study

    overrides = parse_overrides(args.overrides)
    plan = overrides.pop("plan", None)  # the planner: every entry's evaluation, not the models' training
    suites = [s for s in (args.suites or "").split(",") if s]
    entries = [e for e in (args.entries or "").split(",") if e]
    train_seeds = None
    if args.train_seeds is not None:
        try:
            train_seeds = [int(k) for k in args.train_seeds.split(",") if k.strip()]
        except ValueError:
            raise ConfigError(f"--train-seeds {args.train_seeds!r}: expected integers, e.g. 0,1,2") from None
    run_study(
        args.preset,
        args.out,
        seed=args.seed,
        plan=plan,
        suites=suites or None,
        entries=entries or None,
        workers=args.workers,
        shard=parse_shard(args.shard),
        smoke=args.quick,
        force=args.force,
        as_json=args.json,
        overrides=overrides,
        train_seeds=train_seeds,
        device=args.device,
    )
    return 0


_demo_main = _study_main
