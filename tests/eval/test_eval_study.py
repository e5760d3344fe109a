"""`duet study`: presets, stage logic and the paired tables; a `--quick` study end to end (slow)."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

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
    first = run_quick(out)
    rows = first["tables"]["reach"]
    assert {"DUET", "noxattn", "cem-sim", "random", "zero"} <= set(rows)
    for row in rows.values():
        assert row["runs"] >= 1 and math.isfinite(row["fpe_mean"])
        assert row["sr_lo"] <= row["sr"] <= row["sr_hi"]
    assert set(first["paired"]["reach"]) == set(rows) - {"DUET"}
    study = json.loads(Path(first["study"]).read_text())
    assert study["data"]["episodes"] == 4 and not study["data"]["failed"]
    assert set(study["proxy"]["DUET"]) >= {"side/error_over_copy", "wrist/action_over_world"}
    for name in ("DUET", "noxattn"):
        # the loss falls even in a 30-step run: the pipeline learns, not only writes files
        lines = [json.loads(x) for x in (out / "train" / name / "metrics.jsonl").read_text().splitlines()]
        train = [x["loss/total"] for x in lines if x["kind"] == "train"]
        assert train[-1] < train[0]
    assert (out / "study.md").read_text().count("McNemar") >= 1 and (out / "study.png").is_file()

    again = run_quick(out)  # everything is done: every stage is skipped and the tables are the same
    assert again["tables"] == first["tables"]
    study2 = json.loads(Path(again["study"]).read_text())
    assert all(t["skipped"] for t in study2["train"].values())

    # another seed reuses the data and models and evaluates other scenes, next to seed 0's results
    other = run_quick(out, "--seed", "5")
    assert Path(other["study"]) == out / "seed-5" / "study.json"
    study3 = json.loads(Path(other["study"]).read_text())
    assert all(t["skipped"] for t in study3["train"].values())
    seeds = {
        d: {json.loads(p.read_text())["seed"] for p in (d / "eval" / "reach" / "runs" / "DUET").rglob("run*.json")}
        for d in (out, out / "seed-5")
    }
    assert seeds[out] and seeds[out / "seed-5"] and not seeds[out] & seeds[out / "seed-5"]
    # its tables say how long the data it reuses took to collect, not the moment its skipped collection took
    assert study3["data"]["minutes"] == study2["data"]["minutes"] > 0

    # plan.* of --set plans every entry of the same models otherwise, next to the preset's own tables
    tuned = run_quick(out, "--set", "plan.select=best", "--suites", "reach")
    assert Path(tuned["study"]) == out / "plan-select-best" / "study.json"
    study4 = json.loads(Path(tuned["study"]).read_text())
    assert all(t["skipped"] for t in study4["train"].values()) and study4["plan"] == {"select": "best"}
    saved = json.loads((out / "plan-select-best" / "eval" / "reach" / "eval_config.json").read_text())
    assert {e["plan"]["select"] for e in saved["entries"]} == {"best"}
    assert "plan.select" not in (out / "train" / "DUET" / "config.yaml").read_text()


def test_eval_shards_need_trained_models(tmp_path):
    with pytest.raises(ConfigError, match="not trained"):
        S.run_study("cpu", tmp_path / "s", shard=(1, 4))
