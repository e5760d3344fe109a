"""`duet study`: presets, stage logic and the paired tables; a `--quick` study end to end (slow)."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from duetwm.errors import ConfigError
from duetwm.eval import study as S


def test_presets_meet_the_run_counts_they_promise():
    cpu = S.PRESETS["cpu"]
    runs = {s.suite: s for s in cpu.suites}
    assert set(runs) == {"reach", "angled_reach", "lift", "shifts", "camera"}
    from duetwm.eval.runner import suite_tasks

    def total(s):
        return s.runs * len(S.evenly_spaced(suite_tasks(s.suite), s.cases))

    assert total(runs["reach"]) >= 30 and total(runs["angled_reach"]) >= 20
    assert {m.name for m in cpu.models} == {"DUET", "noxattn", "side", "wrist"} and cpu.independent
    assert set(cpu.baselines) == {"random", "zero", "oracle"} and cpu.sim_plan
    demo = S.PRESETS["demo"]
    reach = next(s for s in demo.suites if s.suite == "reach")
    assert total(reach) >= 20
    paper = S.PRESETS["paper"]
    assert all(m.steps == 120_000 and m.config.startswith("paper-") for m in paper.models)


def test_every_preset_config_loads():
    from duetwm.config import load_config

    for p in S.PRESETS.values():
        for m in p.models:
            cfg = load_config(m.config)
            assert cfg.model.variant in ("duet", "noxattn", "single")
        S.with_plan(p, {})  # the preset's shared planner settings are valid PlanConfig fields and values


def test_the_smoke_batch_gives_way_to_the_users_batch(tmp_path):
    # --quick trains its smoke models on 4 clips per step unless the user sets train.batch_size
    smoke = S.quick(S.PRESETS["cpu"]).models[0]
    assert smoke.batch_size == 4

    def trained(study_set):
        return S.model_config(smoke.config, tmp_path, smoke.steps, smoke.overrides(study_set)).train

    assert trained({}).batch_size == 4
    assert trained({"train": {"lr": 1e-3}}).batch_size == 4
    user = trained({"train": {"batch_size": 8, "lr": 1e-3}})
    assert (user.batch_size, user.lr) == (8, 1e-3)
    assert S.model_config("study-duet", tmp_path, 30, S.PRESETS["cpu"].models[0].overrides({})).train.batch_size == 16


def test_the_presets_shared_plan_reaches_every_entry(tmp_path, monkeypatch):
    # Checkpoints trained with another search (here 0.3 rad) are evaluated with the study's own.
    from dataclasses import replace

    import duetwm.train.checkpoint as ck
    from duetwm.config import load_config

    def fake_load(path, with_encoder=False, **kw):
        cfg = load_config("study-single-side" if Path(path).name in ("side", "wrist") else "study-duet")
        return None, replace(cfg, plan=replace(cfg.plan, init_std=(0.03,) * 3 + (0.3,) * 3 + (0.2,), samples=99))

    monkeypatch.setattr(ck, "load_world_model", fake_load)
    cpu = replace(S.PRESETS["cpu"], plan={"init_std": (0.03,) * 3 + (0.05,) * 3 + (0.2,)})
    reach = next(s for s in cpu.suites if s.suite == "reach")
    entries = {e.name: e for e in S.study_entries(cpu, tmp_path, reach)}
    assert set(entries) == {"DUET", "noxattn", "side", "wrist", "independent", "cem-sim", "random", "zero", "oracle"}
    for e in entries.values():
        assert e.plan.init_std == cpu.plan["init_std"], e.name
    assert entries["DUET"].plan.samples == 99  # what the preset does not set stays the checkpoint's
    assert entries["cem-sim"].plan.samples == cpu.sim_plan["samples"]


def test_study_entries_train_and_evaluate_only_the_rows_named(tmp_path, monkeypatch):
    # duet study --entries DUET,side: two models train; the other rows (and cem-sim) are not evaluated
    import duetwm.train.checkpoint as ck
    from duetwm.config import load_config

    monkeypatch.setattr(
        ck, "load_world_model", lambda path, with_encoder=False, **kw: (None, load_config("study-duet"))
    )
    cpu = S.PRESETS["cpu"]
    assert S.entry_names(cpu) == [
        "DUET",
        "noxattn",
        "side",
        "wrist",
        "independent",
        "cem-sim",
        "random",
        "zero",
        "oracle",
    ]
    two = S.only_entries(cpu, ["side", "DUET"])
    assert [m.name for m in two.models] == ["DUET", "side"] and not two.independent and two.baselines == ()
    assert [s.suite for s in two.suites] == [s.suite for s in cpu.suites]
    for suite in two.suites:
        assert [e.name for e in S.study_entries(two, tmp_path, suite)] == ["DUET", "side"]
    joined = S.only_entries(cpu, ["DUET", "side", "wrist", "independent", "cem-sim", "zero"])
    reach = next(s for s in joined.suites if s.suite == "reach")
    names = [e.name for e in S.study_entries(joined, tmp_path, reach)]
    assert names == ["DUET", "side", "wrist", "independent", "cem-sim", "zero"]
    lift = next(s for s in joined.suites if s.suite == "lift")  # cem-sim runs only where the preset runs it
    assert "cem-sim" not in [e.name for e in S.study_entries(joined, tmp_path, lift)]
    assert S.entry_names(S.learned_only(joined)) == ["DUET", "side", "wrist", "independent"]


def test_study_plan_settings_reach_every_entry_and_name_their_directory(tmp_path, monkeypatch):
    # duet study --set plan.select=best: every row searches alike, cem-sim and baselines included
    import duetwm.train.checkpoint as ck
    from duetwm.config import load_config

    monkeypatch.setattr(
        ck, "load_world_model", lambda path, with_encoder=False, **kw: (None, load_config("study-duet"))
    )
    cpu = S.with_plan(S.PRESETS["cpu"], {"select": "best", "normalization": "per_view", "init_std": [0.1] * 7})
    reach = next(s for s in cpu.suites if s.suite == "reach")
    entries = S.study_entries(cpu, tmp_path, reach)
    assert len(entries) == 9
    for e in entries:
        assert (e.plan.select, e.plan.normalization, e.plan.init_std) == ("best", "per_view", (0.1,) * 7), e.name
    assert S.plan_tag({"select": "best", "normalization": "per_view"}) == "plan-normalization-per_view-select-best"
    assert S.plan_tag({"init_std": [0.1, 0.2]}) == "plan-init_std-0.1_0.2"


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"plan": {"bogus": 1}}, r"plan\.bogus"),
        ({"plan": {"select": "worst"}}, r"plan\.select.*worst"),
        ({"plan": {"samples": 2}}, r"plan\.topk"),  # 8 elites of 2 samples: the combination is checked too
        ({"suites": ["reach", "pouring"]}, r"pouring"),
        ({"entries": ["DUET", "bogus"]}, r"bogus.*not in preset"),
        ({"entries": ["random", "zero"]}, r"at least one learned model"),
        ({"entries": ["DUET", "independent", "side"]}, r"independent.*side and wrist"),
    ],
)
def test_bad_study_plan_or_suite_fails_before_any_stage(tmp_path, kw, match):
    with pytest.raises(ConfigError, match=match):
        S.run_study("cpu", tmp_path / "s", **kw)
    assert not (tmp_path / "s").exists()


def test_evenly_spaced_subsets():
    items = list(range(10))
    assert S.evenly_spaced(items, None) == items and S.evenly_spaced(items, 20) == items
    assert S.evenly_spaced(items, 5) == [0, 2, 4, 7, 9] and S.evenly_spaced(items, 1) == [0]
    assert S.evenly_spaced(list(range(100)), 10) == list(range(0, 100, 11))


def test_the_cpu_shift_subset_meets_every_task_background_and_layout():
    from duetwm.sim.tasks import get_suite

    shifts = next(s for s in S.PRESETS["cpu"].suites if s.suite == "shifts")
    picked = S.evenly_spaced(get_suite("shifts"), shifts.cases)
    every = get_suite("shifts")
    for field in ("task", "background", "layout"):
        assert {getattr(c, field) for c in picked} == {getattr(c, field) for c in every}, field


def test_unknown_preset_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="unknown study preset"):
        S.run_study("huge", tmp_path / "s")


def test_default_workers_follow_the_cores_this_process_may_use():
    # one core allowed (as a CI runner pinned to one CPU): one worker, whatever the machine has
    code = "import os; os.sched_setaffinity(0, {0}); from duetwm.eval.study import default_workers; print(default_workers())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "1"
    assert S.default_workers(cap=1) == 1
    assert 1 <= S.default_workers() <= min(8, len(os.sched_getaffinity(0)))


def test_asking_for_a_gpu_that_is_not_there_fails_before_any_stage(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(ConfigError, match="cuda"):
        S.run_study("demo", tmp_path / "s", device="cuda")
    assert not (tmp_path / "s" / "data").exists()


def test_paired_tables_read_the_per_run_files(tmp_path):
    from duetwm.core import write_json
    from duetwm.eval.tables import run_path

    def put(entry, run, ok, fpe):
        write_json(
            run_path(tmp_path, entry, "reach_apple", run),
            {"task": "reach_apple", "run": run, "success": ok, "final_position_error": fpe},
        )

    for r, (a, b) in enumerate([(True, False), (True, False), (True, True), (False, False)]):
        put("DUET", r, a, 0.02 if a else 0.3)
        put("wrist", r, b, 0.03 if b else 0.2)
    t = S.paired_tables(tmp_path, ["DUET", "wrist"], ["reach_apple"], 4, "DUET")
    c = t["wrist"]
    assert list(t) == ["wrist"] and c["pairs"] == 4
    assert (c["only_a"], c["only_b"], c["both"], c["neither"]) == (2, 0, 1, 1)
    assert (c["fpe_wins"], c["fpe_losses"], c["fpe_ties"]) == (3, 1, 0)


def run_quick(out: Path, *extra: str) -> dict:
    env = dict(os.environ)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "duetwm.cli",
            "study",
            "--preset",
            "cpu",
            "--quick",
            "--json",
            "--out",
            str(out),
            *extra,
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout)  # --json: stdout holds only the JSON object


@pytest.mark.slow
def test_quick_study_runs_every_stage_and_resumes(tmp_path):
    out = tmp_path / "study"
    q = out / "quick"  # a smoke test never mixes into the real study's directories
    first = run_quick(out)
    assert Path(first["study"]) == q / "study.json" and not (out / "train").exists()
    rows = first["tables"]["reach"]
    assert {"DUET", "noxattn", "cem-sim", "random", "zero"} <= set(rows)
    for row in rows.values():
        assert row["runs"] >= 1 and math.isfinite(row["fpe_mean"])
        assert row["sr_lo"] <= row["sr"] <= row["sr_hi"]
    assert set(first["paired"]["reach"]) == set(rows) - {"DUET"}
    study = json.loads(Path(first["study"]).read_text())
    assert study["data"]["episodes"] == 4 and not study["data"]["failed"]
    assert set(study["proxy"]["DUET"]) >= {"side/error_over_copy", "wrist/action_over_world"}
    trained = yaml.safe_load((q / "train" / "DUET" / "config.yaml").read_text())
    assert trained["train"]["batch_size"] == 4  # the smoke size's batch, not the preset's 16
    for name in ("DUET", "noxattn"):
        # the loss falls even in a 30-step run: the pipeline learns, not only writes files
        lines = [json.loads(x) for x in (q / "train" / name / "metrics.jsonl").read_text().splitlines()]
        train = [x["loss/total"] for x in lines if x["kind"] == "train"]
        assert train[-1] < train[0]
    assert (q / "study.md").read_text().count("McNemar") >= 1 and (q / "study.png").is_file()

    again = run_quick(out)  # everything is done: every stage is skipped and the tables are the same
    assert again["tables"] == first["tables"]
    study2 = json.loads(Path(again["study"]).read_text())
    assert all(t["skipped"] for t in study2["train"].values())

    # another seed reuses the data and models and evaluates other scenes, next to seed 0's results; with
    # --entries only the rows named (reach alone: the other suites take the same code path)
    other = run_quick(out, "--seed", "5", "--suites", "reach", "--entries", "DUET,random")
    assert Path(other["study"]) == q / "seed-5" / "study.json"
    assert set(other["tables"]["reach"]) == {"DUET", "random"} and set(other["paired"]["reach"]) == {"random"}
    assert sorted(p.name for p in (q / "seed-5" / "eval" / "reach" / "runs").iterdir()) == ["DUET", "random"]
    study3 = json.loads(Path(other["study"]).read_text())
    assert all(t["skipped"] for t in study3["train"].values())
    seeds = {
        d: {json.loads(p.read_text())["seed"] for p in (d / "eval" / "reach" / "runs" / "DUET").rglob("run*.json")}
        for d in (q, q / "seed-5")
    }
    assert seeds[q] and seeds[q / "seed-5"] and not seeds[q] & seeds[q / "seed-5"]
    # its tables say how long the data it reuses took to collect, not the moment its skipped collection took
    assert study3["data"]["minutes"] == study2["data"]["minutes"] > 0

    # plan.* of --set plans every entry of the same models otherwise, next to the preset's own tables
    tuned = run_quick(out, "--set", "plan.select=best", "--suites", "reach", "--entries", "DUET,noxattn")
    assert Path(tuned["study"]) == q / "plan-select-best" / "study.json"
    study4 = json.loads(Path(tuned["study"]).read_text())
    assert all(t["skipped"] for t in study4["train"].values()) and study4["plan"] == {"select": "best"}
    saved = json.loads((q / "plan-select-best" / "eval" / "reach" / "eval_config.json").read_text())
    assert {e["plan"]["select"] for e in saved["entries"]} == {"best"}
    assert "plan.select" not in (q / "train" / "DUET" / "config.yaml").read_text()

    # --train-seeds: seed 1's models train apart on the same data; only the learned entries are evaluated
    # again, and the pooled tables hold both training runs of each
    pooled = run_quick(out, "--train-seeds", "0,1", "--suites", "reach")
    assert Path(pooled["study"]) == q / "train-seeds-0_1" / "study.json"
    seed1 = q / "set-train.seed-1"
    assert not (seed1 / "data").exists() and not (seed1 / "cache").exists()
    assert (seed1 / "train" / "DUET" / "summary.json").is_file()
    assert not (seed1 / "eval" / "reach" / "runs" / "random").exists()
    rows = pooled["tables"]["reach"]
    assert rows["DUET"]["runs"] == 2 * first["tables"]["reach"]["DUET"]["runs"]
    assert rows["random"]["runs"] == first["tables"]["reach"]["random"]["runs"]
    assert set(pooled["per_training_run"]["reach"]["DUET"]) == {"0", "1"}
    assert pooled["paired"]["reach"]["noxattn"]["pairs"] == rows["DUET"]["runs"]
    assert pooled["proxy"]["DUET (seed 0)"] != pooled["proxy"]["DUET (seed 1)"]  # the seed changes the training
    md = (q / "train-seeds-0_1" / "study.md").read_text()
    assert "over training seeds 0, 1" in md and "SR per training run" in md and "DUET (seed 1)" in md


def test_eval_shards_need_trained_models(tmp_path):
    with pytest.raises(ConfigError, match="not trained"):
        S.run_study("cpu", tmp_path / "s", shard=(1, 4))


def test_study_directories_name_the_settings_they_hold():
    assert S.flatten({"train": {"seed": 1, "lr": 3e-3}, "model": {"width": 192}}) == {
        "train.seed": 1,
        "train.lr": 3e-3,
        "model.width": 192,
    }
    assert S.set_tag({"train": {"seed": 1}}) == "set-train.seed-1"
    assert S.set_tag({"model": {"width": 192}, "train": {"lr": 3e-3}}) == "set-model.width-192-train.lr-0.003"
    assert S.train_seed_tag([0, 1, 2]) == "train-seeds-0_1_2"


def test_a_trained_entry_is_reused_only_for_the_config_it_was_trained_with(tmp_path):
    # A finished run of another config (here another width) is refused by name, never reused silently.
    from duetwm.core import write_json, write_text

    run = tmp_path / "train" / "DUET"
    trained = S.model_config("study-duet", tmp_path / "data", 40, {"model": {"width": 64}})
    write_text(run / "config.yaml", trained.to_yaml())
    write_json(run / "summary.json", {"steps": 40})
    with pytest.raises(ConfigError, match=r"model\.width \(trained 64, asked 96\)"):
        S.train_stage("study-duet", tmp_path / "data", tmp_path / "cache", run, 40)
    # the same config is reused, also when the study's data is named by another path (a moved --out)
    again = S.train_stage("study-duet", Path("elsewhere/data"), tmp_path / "cache", run, 40, {"model": {"width": 64}})
    assert again["skipped"]
    assert S.config_changes(trained, trained) == []


def test_a_preempted_training_stops_the_study_with_the_requeue_code(tmp_path, monkeypatch):
    # SIGTERM used to end DUET's training cleanly and the study then went on to train, and would have
    # evaluated, a half-trained model
    import duetwm.train.trainer as trainer
    from duetwm.errors import Preempted

    cut = {"preempted": "SIGTERM", "steps": 394, "total_steps": 1000, "checkpoint": "ckpt/step_00000394"}
    monkeypatch.setattr(trainer, "train", lambda *a, **k: cut)
    with pytest.raises(Preempted, match=r"SIGTERM at step 394/1000 .*step_00000394.*rerun"):
        S.train_stage("study-duet", tmp_path / "data", tmp_path / "cache", tmp_path / "train" / "DUET", 1000)


def test_duet_study_exits_with_the_requeue_code_when_a_stage_is_preempted(tmp_path, monkeypatch, capsys):
    from duetwm.cli import main
    from duetwm.errors import REQUEUE_EXIT_CODE, Preempted

    def preempted(*a, **k):
        raise Preempted("training runs/x stopped by SIGTERM at step 3/10 (checkpoint c); rerun the same command")

    monkeypatch.setattr(S, "run_study", preempted)
    assert main(["study", "--preset", "demo", "--out", str(tmp_path)]) == REQUEUE_EXIT_CODE == 75
    assert "SIGTERM at step 3/10" in capsys.readouterr().err


def test_a_collection_refuses_episodes_of_another_length(tmp_path):
    # `--quick` then the full study into one directory used to mix 16-step episodes into 40-step data
    import numpy as np

    from duetwm.data.lerobot import LeRobotWriter
    from duetwm.errors import DataError
    from duetwm.eval.goal_free import COLLECT_SEED_OFFSET, collect_goal_free

    w = LeRobotWriter(tmp_path / "data", fps=4.0, image_size=(16, 16), robot_type="franka")
    frames = np.zeros((16, 16, 16, 3), np.uint8)
    w.add_episode(frames, frames, np.zeros((16, 7)), None, task="t", extra={"seed": COLLECT_SEED_OFFSET, "steps": 16})
    w.close()
    with pytest.raises(DataError, match=r"episodes of \[16\] steps.*asks for 40"):
        collect_goal_free(tmp_path / "data", 4, 40, 16)


def _fake_run(out: Path, entries: dict, proxy: dict) -> tuple[dict, Path]:
    """A study record and its per-run files: ``entries`` maps an entry to its per-run (success, FPE m)."""
    from duetwm.core import write_json
    from duetwm.eval.tables import run_path

    task = S.evenly_spaced(__import__("duetwm.eval.runner", fromlist=["x"]).suite_tasks("reach"), 1)[0]
    for name, runs in entries.items():
        for r, (ok, fpe) in enumerate(runs):
            rec = {"task": task, "run": r, "success": ok, "final_position_error": fpe, "final_orientation_error": 5.0}
            write_json(run_path(out / "eval" / "reach", name, task, r), rec)
    results = {"entries": {n: {"views": ["side", "wrist"]} for n in entries}}
    study = {"seed": 0, "plan": {}, "data": {"episodes": 3}, "proxy": proxy, "timings": {"train_DUET": 60.0}}
    return {**study, "suites": {"reach": {"results": results}}}, out


def test_pooling_training_runs_pairs_run_k_with_run_k_and_evaluates_model_free_entries_once(tmp_path):
    preset = S.StudyPreset(
        name="t",
        episodes=3,
        steps=8,
        image_size=64,
        models=(S.ModelEntry("DUET", "study-duet", 10), S.ModelEntry("wrist", "study-single-wrist", 10)),
        suites=(S.SuiteRun("reach", runs=4, cases=1),),
        independent=False,
        baselines=("zero",),
    )
    hit, miss = (True, 0.02), (False, 0.3)
    runs = {
        0: _fake_run(
            tmp_path / "s0",
            {"DUET": [hit, hit, hit, miss], "wrist": [hit, miss, miss, miss], "zero": [miss] * 4},
            {"DUET": {"side/error_over_copy": 0.8}},
        ),
        1: _fake_run(
            tmp_path / "s1",
            {"DUET": [hit, miss, miss, miss], "wrist": [hit, hit, miss, miss]},
            {"DUET": {"side/error_over_copy": 0.9}},
        ),
    }
    pooled = S.pool_training_runs(runs, preset)
    rows = pooled["suites"]["reach"]["results"]["entries"]
    assert rows["DUET"]["overall"]["runs"] == 8 and rows["DUET"]["overall"]["sr"] == 50.0
    assert {k: m["sr"] for k, m in rows["DUET"]["per_training_run"].items()} == {"0": 75.0, "1": 25.0}
    assert rows["zero"]["overall"]["runs"] == 4 and list(rows["zero"]["per_training_run"]) == ["0"]
    paired = pooled["suites"]["reach"]["paired"]
    # run k of DUET meets run k of wrist: seed 0 gives only-DUET 2, seed 1 only-wrist 1
    assert (paired["wrist"]["pairs"], paired["wrist"]["only_a"], paired["wrist"]["only_b"]) == (8, 2, 1)
    assert (paired["zero"]["pairs"], paired["zero"]["only_a"], paired["zero"]["only_b"]) == (8, 4, 0)
    assert pooled["proxy"] == {
        "DUET (seed 0)": {"side/error_over_copy": 0.8},
        "DUET (seed 1)": {"side/error_over_copy": 0.9},
    }
    md = S.pooled_markdown(pooled)
    lo, hi = rows["DUET"]["overall"]["sr_crossed_ci"]
    assert f"| DUET | 2 | 8 | 50.0% [22, 78] | [{lo:.0f}, {hi:.0f}] | 75 / 25 | 50.0 ± 35.4 |" in md
    # the crossed interval carries the 75 / 25 split between the two training runs; zero's one run does not vary
    assert lo <= 12.5 and hi >= 87.5 and rows["zero"]["overall"]["sr_crossed_ci"] == [0.0, 0.0]
    # DUET - wrist: (3 - 1) + (1 - 2) = +1 success over 8 pairs
    assert (
        paired["wrist"]["sr_diff"] == 12.5
        and paired["wrist"]["sr_diff_crossed_ci"][0] < 0 < paired["wrist"]["sr_diff_crossed_ci"][1]
    )
    assert "| wrist | 8 | 2 | 1 |" in md and "+12 [" in md
    assert "| zero | 1 | 4 |" in md and "McNemar" in md and "DUET (seed 1)" in md


@pytest.mark.parametrize("seeds, match", [([0, 0], "distinct"), ([], "distinct"), ([-1, 2], "distinct")])
def test_bad_training_seeds_fail_before_any_stage(tmp_path, seeds, match):
    with pytest.raises(ConfigError, match=match):
        S.run_study("cpu", tmp_path / "s", train_seeds=seeds)
    with pytest.raises(ConfigError, match="one way"):
        S.run_study("cpu", tmp_path / "s", train_seeds=[0, 1], overrides={"train": {"seed": 3}})
    assert not (tmp_path / "s").exists()
