"""``duet study``: the paper's comparison as one resumable job — collect, encode, train, evaluate, tables.

Stages (each skipped when its output is complete, so an interrupted study resumes where it stopped):

1. ``collect`` -> ``OUT/data``: goal-free episodes (:mod:`duetwm.eval.goal_free`): random targets over the
   workspace, random yaw and gripper, never aimed at a suite's goal, seeds disjoint from evaluation.
2. ``encode`` -> ``OUT/cache``: the frozen encoder's features of every frame, once.
3. ``train`` -> ``OUT/train/<entry>``: every learned entry of the preset on the cached features.
4. ``eval`` -> ``OUT/eval/<suite>``: every entry (learned models planned with CEM, the independent
   dual-view baseline joining the two single-view runs, ``cem-sim``, ``random``, ``zero``, ``oracle``) on
   every suite with shared per-run seeds (the same scenes and the same CEM noise for every entry).
5. ``tables`` -> ``OUT/study.md``, ``OUT/study.json``, ``OUT/study.png`` (and each suite's
   ``OUT/eval/<suite>/results.png``): SR with 95% Wilson
   intervals, FPE / FAE mean +- std, stage-wise SR for lift, the validation proxy of every model, and
   paired per-seed comparisons of DUET against every other entry (wins / losses / ties, exact McNemar
   and sign-test p-values).

Presets (:data:`PRESETS`): ``demo`` (what ``duet demo`` / ``make demo`` runs, <= 15 min on 2 cores),
``cpu`` (the full CPU study) and ``paper`` (the paper's models, budgets and run counts, for a GPU
cluster; ``--shard i/n`` splits its evaluation across a job array).
"""

from __future__ import annotations

import json
import math
import re
import shutil
import statistics
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from duetwm.errors import ConfigError, Preempted


@dataclass(frozen=True)
class ModelEntry:
    """A learned entry: a model preset trained for ``steps`` optimiser steps.

    Attributes:
        name: row name (and ``OUT/train/<name>``).
        config: model preset (``configs/<config>.yaml``) or YAML path.
        steps: optimiser steps (the preset's schedule is scaled to them).
        batch_size: clips per optimiser step (``None``: the model preset's ``train.batch_size``); the
            smoke-test size of ``--quick`` trains on a few clips per step. A ``--set train.batch_size``
            of the user's wins over it.
    """

    name: str
    config: str
    steps: int
    batch_size: int | None = None

    def overrides(self, study: dict) -> dict:
        """This entry's own batch size with the study's ``--set`` overrides on top (the user's value wins)."""
        from duetwm.config import merge

        return study if self.batch_size is None else merge({"train": {"batch_size": self.batch_size}}, study)


@dataclass(frozen=True)
class SuiteRun:
    """One suite of the study.

    Attributes:
        suite: ``reach``, ``angled_reach``, ``lift``, ``shifts`` or ``camera``.
        runs: runs per case (each with its own shared seed).
        cases: how many of the suite's cases, evenly spaced over its list (``None``: all).
        max_steps: step budget per episode (``None``: the tasks' own, 100 for reach).
        sim_runs: runs per case of the ``cem-sim`` upper bound (0: not run on this suite).
    """

    suite: str
    runs: int
    cases: int | None = None
    max_steps: int | None = None
    sim_runs: int = 0


@dataclass(frozen=True)
class StudyPreset:
    """Everything a study does, stage by stage.

    Attributes:
        name: preset name.
        episodes / steps / image_size: goal-free data: episodes, 0.25 s steps each, render size.
        models: the learned entries; ``side`` and ``wrist`` single-view entries also form the
            independent dual-view entry when ``independent`` is set.
        independent: add the independent dual-view baseline (the side and wrist runs joined).
        suites: the evaluation suites.
        baselines: model-free rows (``random``, ``zero``, ``oracle``).
        plan: planner settings every entry of the study shares, applied over each checkpoint's own
            ``plan`` section, so that every row of a table searches alike (and a study re-evaluated
            with other settings does not need retraining).
        sim_plan: planner overrides of the ``cem-sim`` upper bound (fewer samples: each is a render).
        reference: the entry the paired comparisons are made against.
    """

    name: str
    episodes: int
    steps: int
    image_size: int
    models: tuple[ModelEntry, ...]
    suites: tuple[SuiteRun, ...]
    independent: bool = True
    baselines: tuple[str, ...] = ("random", "zero", "oracle")
    plan: dict = field(default_factory=dict)
    sim_plan: dict = field(default_factory=dict)
    reference: str = "DUET"


def _full_models(steps: int, *configs: str) -> tuple[ModelEntry, ...]:
    """The learned entries of a full study, DUET, noxattn, side and wrist, from these ``configs`` in that
    order, each trained for ``steps`` steps."""
    names = ("DUET", "noxattn", "side", "wrist")
    return tuple(ModelEntry(name, config, steps) for name, config in zip(names, configs, strict=True))


def _full_suites(
    runs: tuple[int, int, int, int, int], max_steps: int | None = None, cases: int | None = None
) -> tuple[SuiteRun, ...]:
    """All five suites with ``runs`` per case (reach, angled_reach, lift, shifts, camera): ``cem-sim`` on
    the two reach suites, ``max_steps`` on all but lift (which keeps its staged budget), ``cases`` on the
    two shift suites."""
    reach, angled_reach, lift, shifts, camera = runs
    return (
        SuiteRun("reach", reach, max_steps=max_steps, sim_runs=1),
        SuiteRun("angled_reach", angled_reach, max_steps=max_steps, sim_runs=1),
        SuiteRun("lift", lift),
        SuiteRun("shifts", shifts, cases=cases, max_steps=max_steps),
        SuiteRun("camera", camera, cases=cases, max_steps=max_steps),
    )


PRESETS: dict[str, StudyPreset] = {
    "demo": StudyPreset(
        name="demo",
        episodes=60,
        steps=40,
        image_size=128,
        models=(ModelEntry("DUET", "demo-duet", 1200), ModelEntry("wrist", "demo-single-wrist", 1200)),
        independent=False,
        baselines=("random", "zero"),
        suites=(SuiteRun("reach", runs=2, max_steps=40), SuiteRun("angled_reach", runs=1, max_steps=30)),
    ),
    "cpu": StudyPreset(
        name="cpu",
        episodes=300,
        steps=40,
        image_size=128,
        models=_full_models(1000, "study-duet", "study-noxattn", "study-single-side", "study-single-wrist"),
        suites=_full_suites((3, 5, 1, 1, 1), max_steps=40, cases=10),
        sim_plan={"samples": 8, "topk": 2, "iterations": 2},
    ),
    "paper": StudyPreset(
        name="paper",
        episodes=3000,
        steps=60,
        image_size=224,
        models=_full_models(
            120_000, "paper-duet-dino", "paper-duet-dino-noxattn", "paper-single-side-dino", "paper-single-wrist-dino"
        ),
        suites=_full_suites((10, 10, 5, 1, 1)),
        sim_plan={"samples": 64, "topk": 8, "iterations": 2},
    ),
}


def quick(preset: StudyPreset) -> StudyPreset:
    """A smoke-test size of any preset: a few episodes, a few steps, one run of a few cases."""
    return replace(
        preset,
        episodes=4,
        steps=16,
        models=tuple(replace(m, steps=30, batch_size=4) for m in preset.models[:2]),  # 4x less compute than 16
        independent=False,
        baselines=tuple(b for b in preset.baselines if b != "oracle"),
        suites=(SuiteRun("reach", runs=1, cases=2, max_steps=8, sim_runs=1 if preset.sim_plan else 0),),
        plan={**preset.plan, "samples": 16, "topk": 4, "iterations": 1},  # a quarter of a step's rollouts
        sim_plan={**preset.sim_plan, "samples": 4, "topk": 2, "iterations": 1},
    )


def evenly_spaced(items: list, n: int | None) -> list:
    """``n`` items spread evenly from the first of ``items`` to the last (all of them for ``None`` or
    ``n >= len``).

    First-to-last spacing matters for the shift suites, whose cases are nested (task, background, layout):
    a stride of ``len / n`` = 10 over the 100 shift cases is a multiple of the 5 layouts and picked one
    layout only; ``(len - 1) / (n - 1)`` = 11 meets every task, background and layout."""
    if n is None or n >= len(items):
        return list(items)
    if n == 1:
        return [items[0]]
    return [items[round(i * (len(items) - 1) / (n - 1))] for i in range(n)]


# --------------------------------------------------------------------------------------------- stages


def model_config(preset: str, data_dir: Path, steps: int, overrides: dict | None = None):
    """A model preset pointed at the study's data, trained for ``steps`` (schedule scaled to them), then the
    user's ``overrides`` (``duet study --set``) on top."""
    from duetwm.config import load_config, merge

    return load_config(
        preset,
        overrides=merge(
            {
                "data": {"sources": [{"format": "lerobot", "root": str(data_dir)}]},
                "train": {
                    "steps": steps,
                    "warmup_steps": max(1, steps // 20),
                    "anneal_steps": max(1, steps // 4),
                    "val_every": max(10, steps // 4),
                    "ckpt_every": max(10, steps // 4),
                    "log_every": max(5, steps // 20),
                },
            },
            overrides or {},
        ),
    )


def config_changes(trained, asked) -> list[str]:
    """The dotted fields whose values differ between two experiment configs, as ``field (trained X, asked
    Y)``. The data sources are left out: they say where the study lies (another working directory or a
    moved ``--out`` names the same data), not what it trains on."""
    from duetwm.config import to_dict

    a, b = flatten(to_dict(trained)), flatten(to_dict(asked))
    keys = sorted(k for k in set(a) | set(b) if k != "data.sources" and a.get(k) != b.get(k))
    return [f"{k} (trained {a.get(k)!r}, asked {b.get(k)!r})" for k in keys]


def train_stage(
    preset: str,
    data_dir: Path,
    cache_dir: Path,
    run_dir: Path,
    steps: int,
    overrides: dict | None = None,
    device: str = "cpu",
) -> dict:
    """Train (or resume, or skip when its ``summary.json`` has ``steps``) one entry on ``device``; returns its
    summary. Raises :class:`Preempted` when a preemption signal stopped the training (its checkpoint is
    written; the same call resumes it)."""
    from duetwm.config import load_config
    from duetwm.train.checkpoint import latest_checkpoint
    from duetwm.train.trainer import train

    cfg = model_config(preset, data_dir, steps, overrides)
    saved = run_dir / "config.yaml"
    if saved.is_file():  # a finished or resumed run must be the one asked for, not an older study's
        changed = config_changes(load_config(saved), cfg)
        if changed:
            raise ConfigError(
                f"{run_dir} was trained with another config: {'; '.join(changed)}. A study's --set model.* / "
                "train.* values train into their own OUT/set-.../ directory; use another --out or delete the run"
            )
    summary_path = run_dir / "summary.json"
    if summary_path.is_file():
        s = json.loads(summary_path.read_text())
        if int(s.get("steps", -1)) >= steps:
            return {**s, "skipped": True}
    s = train(
        cfg, run_dir, cache_dir=cache_dir, resume=latest_checkpoint(run_dir) is not None, device=device, progress=False
    )
    if s["preempted"]:  # the later stages must not train on or evaluate a half-trained model
        raise Preempted(
            f"training {run_dir} stopped by {s['preempted']} at step {s['steps']}/{s['total_steps']} "
            f"(checkpoint {s['checkpoint']}); rerun the same command to resume it"
        )
    return {**s, "skipped": False}


def study_entries(preset: StudyPreset, train_dir: Path, suite: SuiteRun) -> list:
    """The evaluation entries of one suite: learned models, the independent join, cem-sim, baselines."""
    from duetwm.encoders.config import EncoderConfig
    from duetwm.eval.runner import Entry
    from duetwm.train.checkpoint import load_world_model

    def shared(plan):
        return replace(plan, **preset.plan)

    entries, cfgs = [], {}
    for m in preset.models:
        _, cfg = load_world_model(train_dir / m.name, with_encoder=False)
        cfgs[m.name] = cfg
        entries.append(
            Entry(
                name=m.name,
                planner="cem",
                checkpoints=[str(train_dir / m.name)],
                plan=shared(cfg.plan),
                views=list(cfg.model.views),
                image_size=cfg.encoder.image_size,
            )
        )
    ref = cfgs[preset.models[0].name]
    if preset.independent and {"side", "wrist"} <= set(cfgs):
        entries.append(
            Entry(
                name="independent",
                planner="cem",
                checkpoints=[str(train_dir / "side"), str(train_dir / "wrist")],
                plan=shared(cfgs["side"].plan),
                views=["side", "wrist"],
                image_size=ref.encoder.image_size,
            )
        )
    if suite.sim_runs:
        entries.append(
            Entry(
                name="cem-sim",
                planner="cem-sim",
                plan=replace(shared(ref.plan), **preset.sim_plan),
                views=["side", "wrist"],
                image_size=ref.encoder.image_size,
                encoder=EncoderConfig(**asdict(ref.encoder)),
            )
        )
    for b in preset.baselines:
        entries.append(Entry(name=b, planner=b, plan=shared(ref.plan), image_size=ref.encoder.image_size))
    return entries


def eval_stage(
    preset: StudyPreset,
    suite: SuiteRun,
    train_dir: Path,
    out: Path,
    seed: int,
    workers: int,
    shard: tuple[int, int],
    progress: bool,
    device: str = "cpu",
) -> dict:
    """Evaluate every entry on one suite (cem-sim on its own, smaller run count); returns results.json."""
    from duetwm.eval.runner import evaluate, suite_tasks, write_results

    cases = evenly_spaced(suite_tasks(suite.suite), suite.cases)
    entries = study_entries(preset, train_dir, suite)
    main = [e for e in entries if e.planner != "cem-sim"]
    sim = [e for e in entries if e.planner == "cem-sim"]
    kw = dict(shard=shard, workers=workers, progress=progress, max_steps=suite.max_steps, device=device)
    evaluate(main, cases, suite.runs, seed, out, title=f"{suite.suite} ({preset.name} study)", **kw)
    if sim:
        evaluate(sim, cases, min(suite.sim_runs, suite.runs), seed, out, title=f"{suite.suite} (cem-sim)", **kw)
    # one table for all entries: the cem-sim row over its runs, every other row over suite.runs
    runs = {e.name: min(suite.sim_runs, suite.runs) if e.planner == "cem-sim" else suite.runs for e in entries}
    return write_results(out, entries, cases, runs, title=f"{suite.suite} ({preset.name} study)")


# --------------------------------------------------------------------------------------------- tables


def paired_tables(out: Path, entries: list[str], cases: list[str], runs: int, reference: str) -> dict:
    """Paired per-seed comparisons of ``reference`` against every other entry on one suite."""
    from duetwm.eval.runner import load_records
    from duetwm.eval.stats import paired_comparison

    def by_key(name):
        return {(r["task"], r["run"]): r for r in load_records(out, name, cases, runs)}

    ref = by_key(reference)
    return {name: paired_comparison(ref, by_key(name)) for name in entries if name != reference}


def proxy_row(summary: dict) -> dict:
    """The validation proxy of a trained entry (``{view/error_over_copy, view/action_over_world}``)."""
    val = summary.get("val") or {}
    return {k: v for k, v in val.items() if k.endswith(("error_over_copy", "action_over_world"))}


def _fmt_p(p: float) -> str:
    return "n/a" if p is None or math.isnan(p) else (f"{p:.3f}" if p >= 0.001 else "<0.001")


def paired_markdown(ref: str, paired: dict, caption: str, sr_difference: bool = False) -> list[str]:
    """The lines of one suite's paired-comparison table (:func:`paired_tables`), under ``caption``;
    ``sr_difference`` adds the SR difference with its crossed-bootstrap interval (pooled studies)."""
    extra = (" SR difference (pts) [95%, crossed] |", ":-:|") if sr_difference else ("", "")
    lines = [
        caption,
        "",
        f"| {ref} vs | pairs | only {ref} | only other | McNemar p | FPE W / L / T | sign p |{extra[0]}",
        f"|:--|:-:|:-:|:-:|:-:|:-:|:-:|{extra[1]}",
    ]
    for name, c in paired.items():
        diff = ""
        if sr_difference:
            lo, hi = c["sr_diff_crossed_ci"]
            diff = f" {c['sr_diff']:+.0f} [{lo:+.0f}, {hi:+.0f}] |"
        lines.append(
            f"| {name} | {c['pairs']} | {c['only_a']} | {c['only_b']} | {_fmt_p(c['mcnemar_p'])} | "
            f"{c['fpe_wins']} / {c['fpe_losses']} / {c['fpe_ties']} | {_fmt_p(c['fpe_sign_p'])} |{diff}"
        )
    return lines + [""]


def study_markdown(study: dict, title: str | None = None, intro: str | None = None, suite_lines=None) -> str:
    """``study.md``: data, proxies, every suite's table and its paired comparisons, stage times.

    ``title`` / ``intro`` replace the heading and add a paragraph under it; ``suite_lines(study)`` renders
    the suites (default: each suite's results table and its paired comparisons), as the pooled tables of
    several training runs do (:func:`pooled_markdown`)."""
    lines = [title or f"# Study `{study['preset']}`", ""] + ([intro, ""] if intro else [])
    if study.get("plan"):
        cells = ", ".join(f"`{k}: {v}`" for k, v in sorted(study["plan"].items()))
        lines += [f"Every entry planned with {cells} over the preset's planner settings.", ""]
    d = study.get("data") or {}
    lines += [
        f"Data: {d.get('episodes')} goal-free episodes, {d.get('frames')} frames at 4 FPS "
        f"({d.get('minutes', float('nan')):.1f} min to collect); seed {study['seed']}.",
        "",
    ]
    if study.get("proxy"):
        lines += [
            "## Validation proxy (held-out episodes)",
            "",
            "| Entry | side error/copy ↓ | side action/world ↑ | wrist error/copy ↓ | wrist action/world ↑ |",
            "|:--|:-:|:-:|:-:|:-:|",
        ]
        for name, p in study["proxy"].items():
            cells = [
                f"{p[k]:.3f}" if k in p else "--"
                for k in (
                    "side/error_over_copy",
                    "side/action_over_world",
                    "wrist/error_over_copy",
                    "wrist/action_over_world",
                )
            ]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += (suite_lines or _suite_tables)(study)
    lines += ["## Stage times", "", "| stage | minutes |", "|:--|--:|"]
    lines += [f"| {k} | {v / 60:.1f} |" for k, v in study["timings"].items()]
    return "\n".join(lines) + "\n"


def _suite_tables(study: dict) -> list[str]:
    """Each suite's results table (the aggregate, without the per-task breakdowns) and its paired tests."""
    lines, ref = [], study["reference"]
    for s in study["suites"].values():
        lines += [s["table"].split("\n### ")[0].rstrip(), ""]
        if s.get("paired"):
            lines += paired_markdown(
                ref,
                s["paired"],
                f"Paired per seed, {ref} against each entry (same scenes, same CEM noise): success "
                f"only-{ref} / only-other (exact McNemar p), and FPE wins / losses / ties (ties < 0.5 cm; "
                "exact sign-test p).",
            )
    return lines


def pool_training_runs(runs: dict[int, tuple[dict, Path]], preset: StudyPreset) -> dict:
    """One study record over several training seeds of the same preset (``{seed: (study, results dir)}``).

    A learned entry's row pools the runs of all its training runs (the same scenes and CEM noise for
    each) and keeps every training run's own metrics (``per_training_run``); an entry that does not
    depend on training (cem-sim, random, zero, oracle) keeps the one evaluation the first seed made.
    The paired comparisons pair the reference's training run K with the other entry's training run K,
    run by run (a model-free entry's one run serves every K), so they count the spread between training
    runs as well as between scenes.
    """
    from duetwm.eval.runner import load_records, suite_tasks
    from duetwm.eval.stats import crossed_bootstrap, paired_comparison
    from duetwm.eval.tables import summarize

    seeds = sorted(runs)
    first = runs[seeds[0]][0]
    learned = [m.name for m in preset.models] + (["independent"] if preset.independent else [])
    suites = {}
    for s in preset.suites:
        if s.suite not in first["suites"]:
            continue
        cases = evenly_spaced(suite_tasks(s.suite), s.cases)
        names = list(first["suites"][s.suite]["results"]["entries"])

        entries, keyed, table = {}, {}, {}
        for name in names:
            per = {
                k: load_records(runs[k][1] / "eval" / s.suite, name, cases, s.runs)
                for k in (seeds if name in learned else seeds[:1])
            }
            entries[name] = {
                "views": first["suites"][s.suite]["results"]["entries"][name].get("views", []),
                "overall": summarize([r for recs in per.values() for r in recs]),
                "per_training_run": {str(k): summarize(recs) for k, recs in per.items()},
            }
            # a model-free entry's one evaluation meets every training run K of the reference
            keyed[name] = {(k, r["task"], r["run"]): r for k in seeds for r in per.get(k, per[seeds[0]])}
            table[name] = _success_table(keyed[name], seeds)  # [training run, scene]
            entries[name]["overall"]["sr_crossed_ci"] = list(crossed_bootstrap(table[name]))
        ref = preset.reference
        paired = {n: paired_comparison(keyed[ref], keyed[n]) for n in names if n != ref} if ref in keyed else {}
        for n, p in paired.items():
            diff = table[ref] - table[n]
            p["sr_diff"] = 100.0 * float(diff.mean())
            p["sr_diff_crossed_ci"] = list(crossed_bootstrap(diff))
        suites[s.suite] = {"results": {"entries": entries}, "paired": paired}
    return {
        "preset": preset.name,
        "seed": first["seed"],
        "train_seeds": seeds,
        "plan": first["plan"],
        "reference": preset.reference,
        "data": first["data"],
        "proxy": {f"{n} (seed {k})": p for k in seeds for n, p in runs[k][0]["proxy"].items()},
        "suites": suites,
        "timings": {f"{name} (seed {k})": v for k in seeds for name, v in runs[k][0]["timings"].items()},
        "studies": {str(k): str(runs[k][1] / "study.json") for k in seeds},
    }


def _success_table(keyed: dict, seeds: list[int]):
    """``[training run, scene]`` successes (1 / 0) of ``{(seed, task, run): record}``, over the scenes every
    training run has."""
    import numpy as np

    scenes = sorted(set.intersection(*({(t, r) for (k, t, r) in keyed if k == s} for s in seeds)))
    return np.array([[float(keyed[(s, t, r)]["success"]) for t, r in scenes] for s in seeds])


def per_training_run(study: dict) -> dict:
    """``{suite: {entry: {seed: SR}}}`` of a pooled study (:func:`pool_training_runs`)."""
    return {
        suite: {n: {k: m["sr"] for k, m in e["per_training_run"].items()} for n, e in s["results"]["entries"].items()}
        for suite, s in study["suites"].items()
    }


def pooled_markdown(study: dict) -> str:
    """``study.md`` of a study pooled over training seeds (:func:`pool_training_runs`): each suite's pooled
    rows with every training run's SR, the paired comparisons, the proxy of every training run."""
    intro = (
        "Every learned entry trained once per seed (`train.seed`) on the same data, each training run evaluated "
        f"on the same scenes and CEM noise (evaluation seed {study['seed']}); cem-sim and the model-free entries do "
        "not depend on training and ran once. A pooled SR's Wilson interval treats every run as independent, so "
        "it leaves out the spread between training runs; the crossed interval resamples training runs and scenes "
        "independently (a two-way bootstrap, 4000 draws), so it carries both. With three training runs it is "
        "coarse: read it with the per-run SRs and their standard deviation (n - 1)."
    )
    seeds = ", ".join(map(str, study["train_seeds"]))
    return study_markdown(
        study, title=f"# Study `{study['preset']}` over training seeds {seeds}", intro=intro, suite_lines=_pooled_tables
    )


def _pooled_tables(study: dict) -> list[str]:
    from duetwm.eval.tables import mean_std, sr_interval

    lines, ref = [], study["reference"]
    for suite, s in study["suites"].items():
        lines += [
            f"## {suite}",
            "",
            "| Entry | Training runs | Runs | SR pooled (%) [95% Wilson] ↑ | [95%, crossed] | SR per training run (%) | "
            "mean ± std | Held (%) | FPE (cm) ↓ | FAE (°) ↓ |",
            "|:--|:-:|:-:|:-:|:-:|:-:|:-:|:-:|:-:|:-:|",
        ]
        for name, e in s["results"]["entries"].items():
            m, per = e["overall"], [p["sr"] for p in e["per_training_run"].values()]
            spread = mean_std(statistics.mean(per), statistics.stdev(per)) if len(per) > 1 else "--"
            held = "--" if math.isnan(m.get("held", math.nan)) else f"{m['held']:.0f}"
            lo, hi = m["sr_crossed_ci"]
            lines.append(
                f"| {name} | {len(per)} | {m['runs']} | {sr_interval(m)} | [{lo:.0f}, {hi:.0f}] | "
                f"{' / '.join(f'{v:.0f}' for v in per)} | "
                f"{spread} | {held} | {mean_std(m['fpe_mean'], m['fpe_std'])} | {mean_std(m['fae_mean'], m['fae_std'])} |"
            )
        lines.append("")
        if s["paired"]:
            lines += paired_markdown(
                ref,
                s["paired"],
                f"Paired, {ref}'s training run K against the other entry's training run K, run by run: "
                f"only-{ref} / only-other successes (exact McNemar p), FPE wins / losses / ties (sign p); the SR "
                "difference's interval resamples training runs and scenes (crossed bootstrap).",
                sr_difference=True,
            )
    return lines


def headline(study: dict) -> dict:
    """``{suite: {entry: {runs, sr, sr_lo, sr_hi, fpe_mean, fpe_std, fae_mean, fae_std, stage_sr, unstable}}}``."""
    return {
        suite: {n: e["overall"] for n, e in s["results"]["entries"].items()} for suite, s in study["suites"].items()
    }


def plot_study(study: dict, path: Path) -> None:
    """One panel per suite: every entry's SR with its 95% Wilson interval (PNG, written atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    suites = headline(study)
    if not suites:
        return
    fig, axes = plt.subplots(1, len(suites), figsize=(3.2 * len(suites) + 1, 3.6), squeeze=False)
    for ax, (suite, rows) in zip(axes[0], suites.items()):
        names = list(rows)
        sr = np.array([rows[n]["sr"] for n in names])
        lo = np.array([rows[n].get("sr_lo", np.nan) for n in names])
        hi = np.array([rows[n].get("sr_hi", np.nan) for n in names])
        x = np.arange(len(names))
        ax.bar(x, sr, color=["tab:blue" if n == study["reference"] else "tab:gray" for n in names])
        yerr = np.clip([sr - lo, hi - sr], 0.0, None)  # Wilson bounds equal SR at 0% and 100% (rounding)
        ax.errorbar(x, sr, yerr=yerr, fmt="none", ecolor="black", capsize=3)
        ax.set_xticks(x)
        ax.set_xticklabels(names, rotation=45, ha="right", fontsize=8)
        ax.set_ylim(0, 100)
        ax.set_title(suite, fontsize=10)
    axes[0][0].set_ylabel("SR (%), 95% Wilson interval")
    fig.tight_layout()
    from duetwm.core import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------- run


def default_workers(cap: int = 8) -> int:
    """Collection / evaluation processes when none are asked for: the CPU cores this process may use, at
    most ``cap``. Simulation and rendering are single-threaded per episode, so on the 2-core machine two
    processes collect 2.3x faster than one (6.1 vs 2.6 s per episode, docs/results.md)."""
    import os

    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # macOS and Windows have no affinity masks
        cores = os.cpu_count() or 1
    return max(1, min(cap, cores))


def _tag(prefix: str, settings: dict) -> str:
    """``prefix-KEY-VALUE-...`` over the sorted dotted keys of ``settings``, file-system safe."""

    def word(v) -> str:
        v = "_".join(map(str, v)) if isinstance(v, (list, tuple)) else str(v)
        return re.sub(r"[^A-Za-z0-9_.]+", "_", v)

    return prefix + "-" + "-".join(f"{k}-{word(v)}" for k, v in sorted(settings.items()))


def plan_tag(plan: dict) -> str:
    """The directory of a study evaluated with planner settings ``plan`` over the preset's:
    ``{"select": "best", "normalization": "per_view"}`` -> ``plan-normalization-per_view-select-best``."""
    return _tag("plan", plan)


def flatten(settings: dict, prefix: str = "") -> dict:
    """A nested mapping as dotted keys: ``{"train": {"seed": 1}}`` -> ``{"train.seed": 1}``."""
    flat = {}
    for k, v in settings.items():
        if isinstance(v, dict):
            flat.update(flatten(v, f"{prefix}{k}."))
        else:
            flat[f"{prefix}{k}"] = v
    return flat


def set_tag(overrides: dict) -> str:
    """The directory of a study whose models are trained with ``overrides`` (``duet study --set model.*``,
    ``train.*``): ``{"train": {"seed": 1}}`` -> ``set-train.seed-1``."""
    return _tag("set", flatten(overrides))


def train_seed_tag(seeds: list[int]) -> str:
    """The directory of the tables pooled over training seeds: ``[0, 1, 2]`` -> ``train-seeds-0_1_2``."""
    return "train-seeds-" + "_".join(map(str, seeds))


def with_plan(preset: StudyPreset, plan: dict) -> StudyPreset:
    """``preset`` with the planner settings ``plan`` laid over its shared ones, checked against its first
    model's plan (an unknown field or a bad value fails here, before any stage runs)."""
    from duetwm.config import from_dict, merge, to_dict
    from duetwm.plan.config import PlanConfig

    base = model_config(preset.models[0].config, Path("."), preset.models[0].steps).plan
    cfg = from_dict(PlanConfig, merge(to_dict(base), {**to_dict(preset.plan), **plan}), "plan")
    return replace(preset, plan={**preset.plan, **{k: getattr(cfg, k) for k in plan}})


def only_suites(preset: StudyPreset, names: list[str]) -> StudyPreset:
    """``preset`` evaluated on the suites ``names`` only (in the preset's order)."""
    known = [s.suite for s in preset.suites]
    unknown = sorted(set(names) - set(known))
    if unknown:
        raise ConfigError(f"--suites {','.join(names)}: {unknown} not in preset {preset.name!r} (it has {known})")
    return replace(preset, suites=tuple(s for s in preset.suites if s.suite in names))


def entry_names(preset: StudyPreset) -> list[str]:
    """Every row a study of ``preset`` evaluates: its learned models, the independent join, cem-sim (on the
    suites that run it) and the model-free baselines."""
    return (
        [m.name for m in preset.models]
        + (["independent"] if preset.independent else [])
        + (["cem-sim"] if any(s.sim_runs for s in preset.suites) else [])
        + list(preset.baselines)
    )


def only_entries(preset: StudyPreset, names: list[str]) -> StudyPreset:
    """``preset`` trained and evaluated for the entries ``names`` only (``duet study --entries``): the tables
    hold them only, and the same command without it later trains and adds the others."""
    known = entry_names(preset)
    unknown = sorted(set(names) - set(known))
    if unknown:
        raise ConfigError(f"--entries {','.join(names)}: {unknown} not in preset {preset.name!r} (it has {known})")
    models = tuple(m for m in preset.models if m.name in names)
    if not models:
        raise ConfigError(
            f"--entries {','.join(names)}: name at least one learned model of preset {preset.name!r} "
            f"({[m.name for m in preset.models]}): its encoder and planner are what the other rows share"
        )
    if "independent" in names and not {"side", "wrist"} <= set(names):
        raise ConfigError(f"--entries {','.join(names)}: 'independent' joins the side and wrist models; name them too")
    return replace(
        preset,
        models=models,
        independent=preset.independent and "independent" in names,
        baselines=tuple(b for b in preset.baselines if b in names),
        suites=tuple(s if "cem-sim" in names else replace(s, sim_runs=0) for s in preset.suites),
    )


def learned_only(preset: StudyPreset) -> StudyPreset:
    """``preset`` without the entries that do not depend on training (cem-sim, random, zero, oracle):
    what another training seed evaluates."""
    return replace(preset, baselines=(), suites=tuple(replace(s, sim_runs=0) for s in preset.suites))


def run_study(
    preset: str | StudyPreset,
    out: str | Path,
    *,
    seed: int = 0,
    plan: dict | None = None,
    suites: list[str] | None = None,
    entries: list[str] | None = None,
    workers: int | None = None,
    shard: tuple[int, int] = (0, 1),
    smoke: bool = False,
    force: bool = False,
    as_json: bool = False,
    overrides: dict | None = None,
    train_seeds: list[int] | None = None,
    device: str | None = None,
) -> dict:
    """Run (or resume) a study; writes ``OUT/study.{json,md,png}`` and returns the study record.

    The data and the trained models do not depend on ``seed``, which moves only the evaluation seeds:
    another seed reuses them and writes its evaluation and tables under ``OUT/seed-S/``, next to seed
    0's, so that the spread over seeds is a few more evaluations, not a new study.

    ``plan`` (``duet study --set plan.KEY=VALUE``): planner settings laid over the preset's for every
    entry, cem-sim and the baselines included, so that the rows stay comparable. The models do not depend
    on them either: the evaluation and tables go to ``OUT/[seed-S/]plan-KEY-VALUE.../``
    (:func:`plan_tag`), next to the preset's own. ``suites``: evaluate only these (the tables hold them
    only; the same command without it later adds the others, finished runs being skipped). ``entries``:
    train and evaluate only these rows (:func:`only_entries`), in the same way.

    ``overrides`` (a nested mapping, ``duet study --set model.*`` / ``train.*``) go on top of every entry's
    model config. Such models are not the preset's, so they train, evaluate and write their tables under
    ``OUT/set-KEY-VALUE.../`` (:func:`set_tag`), on the preset's data (and its feature cache unless the
    overrides change the encoder or the data settings).

    ``train_seeds`` (``duet study --train-seeds 0,1,2``): train every learned entry once per seed
    (``train.seed``; seed 0 is the preset's own run, the others live under ``OUT/set-train.seed-K/``),
    evaluate each on the same scenes and CEM noise, and pool them (:func:`pool_training_runs`) into
    ``OUT/[seed-S/][plan-.../]train-seeds-0_1_2/``. Entries that do not depend on training (cem-sim and the
    model-free baselines) are evaluated once, with seed 0's models.

    ``--quick`` (``smoke``) runs a smoke-test size of the preset under ``OUT/quick/``, so that it never
    mixes its few short episodes and briefly trained models into a real study's directories.
    ``workers`` (collection and evaluation processes): ``None`` is :func:`default_workers`. ``device``
    (encoding, training, the learned models' planning): ``None`` is CUDA where available, else the CPU."""
    from duetwm.config import merge
    from duetwm.doctor import warn_if_cores_busy
    from duetwm.train.dist import resolve_device

    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ConfigError(f"--preset {preset!r}: unknown study preset (known: {sorted(PRESETS)})")
        preset = PRESETS[preset]
    out = Path(out)
    if smoke:
        preset, out = quick(preset), out / "quick"
    if plan:
        preset = with_plan(preset, plan)
    if suites:
        preset = only_suites(preset, suites)
    if entries:
        preset = only_entries(preset, entries)
    overrides = overrides or {}
    if train_seeds is not None:
        if not train_seeds or len(set(train_seeds)) != len(train_seeds) or min(train_seeds) < 0:
            raise ConfigError(f"--train-seeds {train_seeds}: give distinct seeds >= 0, e.g. 0,1,2")
        if "seed" in (overrides.get("train") or {}):
            raise ConfigError("--train-seeds and --set train.seed: give the training seeds one way")
    workers = default_workers() if workers is None else workers
    device = str(resolve_device(device))
    if workers < 1:
        raise ConfigError(f"--workers {workers}: must be >= 1")
    warn_if_cores_busy(f"[study {preset.name}]", device)  # after the checks: a bad value fails at once
    if force and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    log = (lambda *a: print(*a, file=sys.stderr)) if as_json else print
    kw = dict(seed=seed, plan=plan, workers=workers, shard=shard, smoke=smoke, progress=not as_json, log=log)

    if not train_seeds:
        study, results = _run_one(preset, out, overrides, device=device, **kw)
        md, extra = study_markdown(study), {}
    else:
        seeds, runs = sorted(train_seeds), {}
        for k in seeds:
            over = merge(overrides, {"train": {"seed": k}}) if k else overrides  # seed 0: the preset's own run
            log(f"[study {preset.name}] training seed {k}")
            # cem-sim and the model-free rows do not depend on training: the first seed evaluates them once
            one = preset if k == seeds[0] else learned_only(preset)
            runs[k] = _run_one(one, out, over, device=device, **kw)
        study = pool_training_runs(runs, preset)
        results = runs[seeds[0]][1] / train_seed_tag(seeds)
        md, extra = pooled_markdown(study), {"per_training_run": per_training_run(study)}
        save_study(results, study, md)
    tables = {"tables": headline(study), **extra, "proxy": study["proxy"]}
    tables["paired"] = {k: v["paired"] for k, v in study["suites"].items()}
    if as_json:
        print(
            json.dumps(
                {
                    "preset": preset.name,
                    "seed": seed,
                    **tables,
                    "timings": study["timings"],
                    "study": str(results / "study.json"),
                },
                indent=1,
            )
        )
    else:
        print(md)
        print(f"[study] {results / 'study.md'}, {results / 'study.json'}, {results / 'study.png'}")
    return study


def _run_one(
    preset: StudyPreset,
    out: Path,
    overrides: dict,
    *,
    seed: int,
    plan: dict | None,
    workers: int,
    shard: tuple[int, int],
    smoke: bool,
    progress: bool,
    log,
    device: str,
) -> tuple[dict, Path]:
    """Every stage of one study (the models of ``overrides``); returns the study record and its directory."""
    from duetwm.eval.goal_free import collect_goal_free
    from duetwm.eval.runner import suite_tasks
    from duetwm.train.cache import encode_dataset

    root = out / set_tag(overrides) if overrides else out  # models other than the preset's live apart
    data_dir, train_dir = out / "data", root / "train"
    cache_dir = (root if {"encoder", "data"} & set(overrides) else out) / "cache"
    results = root if seed == 0 else root / f"seed-{seed}"
    if plan:
        results = results / plan_tag(plan)
    results.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}

    def timed(name, fn):
        t0 = time.perf_counter()
        r = fn()
        timings[name] = time.perf_counter() - t0
        return r

    if shard[1] > 1:  # a job array shares one --out: only the evaluation is split, on trained models
        missing = [m.name for m in preset.models if not (train_dir / m.name / "summary.json").is_file()]
        if missing:
            raise ConfigError(
                f"--shard {shard[0]}/{shard[1]}: entries {missing} are not trained in {train_dir}; "
                f"run `duet study --preset {preset.name} --out {out}` once without --shard "
                "(it collects, encodes and trains, then evaluates), or train first, then start the shards"
            )
    prev = results / "study.json"
    old = json.loads(prev.read_text()) if prev.is_file() else {}
    if shard[1] == 1:
        log(
            f"[study {preset.name}] 1 collect {preset.episodes} goal-free episodes x {preset.steps} steps -> {data_dir}"
        )
        data = timed(
            "collect",
            lambda: collect_goal_free(
                data_dir, preset.episodes, preset.steps, preset.image_size, seed=0, workers=workers, progress=progress
            ),
        )
        if data["failed"]:
            log(f"[study] {len(data['failed'])} episode(s) not written (unstable simulation): {data['failed']}")
        log(f"[study {preset.name}] 2 encode -> {cache_dir}")
        timed(
            "encode",
            lambda: encode_dataset(
                model_config(preset.models[0].config, data_dir, 100, overrides),
                cache_dir,
                device=device,
                progress=progress,
            ),
        )
        summaries = {}
        for m in preset.models:
            log(f"[study {preset.name}] 3 train {m.name} ({m.config}, {m.steps} steps) -> {train_dir / m.name}")
            summaries[m.name] = timed(
                f"train_{m.name}",
                lambda m=m: train_stage(
                    m.config, data_dir, cache_dir, train_dir / m.name, m.steps, m.overrides(overrides), device
                ),
            )
    else:  # an evaluation shard: the data and models are finished and shared
        data = dict(old.get("data") or {"episodes": None, "frames": None, "failed": []})
        summaries = {
            m.name: {**json.loads((train_dir / m.name / "summary.json").read_text()), "skipped": True}
            for m in preset.models
        }
    suites = {}
    for s in preset.suites:
        cases = evenly_spaced(suite_tasks(s.suite), s.cases)
        log(f"[study {preset.name}] 4 evaluate {s.suite}: {s.runs} run(s) x {len(cases)} case(s)")
        res = timed(
            f"eval_{s.suite}",
            lambda s=s: eval_stage(
                preset, s, train_dir, results / "eval" / s.suite, seed, workers, shard, progress, device
            ),
        )
        names = list(res["entries"])
        suites[s.suite] = {
            "results": res,
            "table": (results / "eval" / s.suite / "results.md").read_text(),
            "paired": paired_tables(results / "eval" / s.suite, names, cases, s.runs, preset.reference)
            if preset.reference in names
            else {},
        }
    for k, v in old.get("timings", {}).items():  # a resumed study adds the time its earlier runs took
        timings[k] = timings.get(k, 0.0) + v
    base = out / "study.json"  # a seed or plan run reuses the data that the preset's own run collected
    reused = results != out and base.is_file()
    data["minutes"] = json.loads(base.read_text())["data"]["minutes"] if reused else timings.get("collect", 0.0) / 60
    study = {
        "preset": preset.name,
        "seed": seed,
        "smoke": smoke,
        "plan": plan or {},
        "reference": preset.reference,
        "data": data,
        "train": {
            n: {k: s.get(k) for k in ("steps", "wall_s", "params_trainable", "skipped")} for n, s in summaries.items()
        },
        "proxy": {n: proxy_row(s) for n, s in summaries.items()},
        "suites": suites,
        "timings": timings,
        "preset_settings": asdict(preset),
    }
    save_study(results, study, study_markdown(study))
    return study, results


def save_study(results: Path, study: dict, md: str) -> None:
    """``RESULTS/study.json``, ``study.png`` and ``study.md`` (each written atomically)."""
    from duetwm.core import write_json, write_text

    write_json(results / "study.json", study)
    plot_study(study, results / "study.png")
    write_text(results / "study.md", md)
