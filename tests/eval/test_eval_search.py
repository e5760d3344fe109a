"""The planner search sweep (duetwm.eval.search): points, resumable runs, SR-vs-compute table and plot."""

import json

import pytest

from duetwm.errors import ConfigError
from duetwm.eval import runner
from duetwm.eval.runner import run_path, suite_tasks
from duetwm.eval.search import PAPER_POINT, SearchPoint, grid, run_search
from duetwm.eval.stats import wilson_interval
from duetwm.plan.analytic import AnalyticWorldModel
from duetwm.plan.config import PlanConfig


def test_grid_points_names_and_costs():
    pts = grid(samples=(16, 800), iterations=(1, 2), warm_starts=(False, True), elite_fractions=(50 / 800, 0.125))
    names = [p.name for p in pts]
    assert len(names) == len(set(names)) == 2 * 2 * 2 * (2 + 1)  # N x I x warm x (two CEM fractions + MPPI)
    assert [p.rollouts for p in pts] == sorted(p.rollouts for p in pts)  # cheapest first
    assert PAPER_POINT.name == "cem-N800-I2-k50-cold" and PAPER_POINT.name in names
    assert PAPER_POINT.rollouts == 800 * 2 + 2  # samples of both iterations + baseline + final plan
    mppi = [p for p in pts if p.optimizer == "mppi"]
    assert len(mppi) == 8 and all(p.topk is None for p in mppi)
    # fractions that give the same top-k at small N are one point
    assert (
        len(
            grid(samples=(8,), iterations=(1,), warm_starts=(False,), optimizers=("cem",), elite_fractions=(0.1, 0.125))
        )
        == 1
    )
    plan = SearchPoint("cem", 64, 3, True, 0.125).plan(PlanConfig(temperature=0.1, horizon=2, execute=1))
    assert (plan.samples, plan.iterations, plan.topk, plan.warm_start, plan.temperature, plan.horizon) == (
        64, 3, 8, True, 0.1, 2,
    )  # fmt: skip
    with pytest.raises(ConfigError, match="elite_fraction"):
        SearchPoint("cem", 16, 1, False, None)
    with pytest.raises(ConfigError, match="optimizer"):
        SearchPoint("adam", 16, 1, False, 0.1)


def _search(tmp_path, points, reference):
    return run_search(
        "analytic",
        tmp_path,
        {"reach": ["t0", "t1"], "angled_reach": ["t0"]},
        points,
        runs=2,
        base_plan=PlanConfig(temperature=0.1, chunk_size=64),
        views=["side", "wrist"],
        image_size=None,
        reference=reference,
        progress=False,
    )


def test_search_runs_every_point_resumes_and_writes_the_table(point_env, tmp_path, monkeypatch):
    model = AnalyticWorldModel(views=("side", "wrist"))
    monkeypatch.setattr(runner, "load_entry_model", lambda entry, device="cpu": model)
    points = grid(samples=(2, 16), iterations=(1, 2), warm_starts=(False,), elite_fractions=(0.25,))
    ref = SearchPoint("cem", 16, 2, False, 0.25)
    summary = _search(tmp_path, points, ref)
    assert len(point_env.resets) == len(points) * 3 * 2  # every point, every case (2 + 1), 2 runs
    for suite, n_cases in (("reach", 2), ("angled_reach", 1)):
        s = summary["suites"][suite]
        assert s["complete"] and [r["point"] for r in s["rows"]] == [p.name for p in points]
        saved = {
            e["name"]: e["plan"] for e in json.loads((tmp_path / suite / "eval_config.json").read_text())["entries"]
        }
        for p, row in zip(points, s["rows"]):
            # the runs were planned with the point's settings
            plan = saved[p.name]
            assert (plan["optimizer"], plan["samples"], plan["iterations"], plan["warm_start"]) == (
                p.optimizer, p.samples, p.iterations, p.warm_start,
            )  # fmt: skip
            if p.topk is not None:
                assert plan["topk"] == p.topk
            # SR and its interval come from the per-run records
            recs = [
                json.loads(run_path(tmp_path / suite, p.name, t, r).read_text())
                for t in ["t0", "t1"][:n_cases]
                for r in range(2)
            ]
            wins = sum(bool(r["success"]) for r in recs)
            assert row["runs"] == len(recs) and row["sr"] == pytest.approx(100 * wins / len(recs))
            assert (row["sr_lo"], row["sr_hi"]) == pytest.approx(wilson_interval(wins, len(recs)))
            assert row["rollouts_per_step"] == p.samples * p.iterations + 2 and row["plan_seconds_median"] > 0
        # an exact model with the largest search reaches every goal
        ref_row = next(r for r in s["rows"] if r["point"] == ref.name)
        assert ref_row["sr"] == 100.0
        cheapest = s["cheapest_within_reference_interval"]
        first = next(r for r in s["rows"] if r["sr"] >= ref_row["sr_lo"])
        assert cheapest["point"] == first["point"]
        assert cheapest["fewer_rollouts_than_reference"] == pytest.approx(ref.rollouts / first["rollouts_per_step"])
    md = (tmp_path / "search.md").read_text()
    assert md.count("| cem-N16-I2-k4-cold (reference) |") == 2 and "## angled_reach" in md
    assert (tmp_path / "search.png").stat().st_size > 1000
    assert json.loads((tmp_path / "search.json").read_text()) == json.loads(json.dumps(summary))
    # resumable: finished points are not run again; a new point runs alone
    n = len(point_env.resets)
    _search(tmp_path, points, ref)
    assert len(point_env.resets) == n
    extra = SearchPoint("mppi", 4, 1, True)
    again = _search(tmp_path, [*points, extra], ref)
    assert len(point_env.resets) == n + 3 * 2
    assert extra.name in [r["point"] for r in again["suites"]["reach"]["rows"]]


def test_point_names_parse_back_and_bad_names_are_refused():
    for p in grid(samples=(16, 800), iterations=(1, 3), warm_starts=(False, True), elite_fractions=(50 / 800, 0.125)):
        back = SearchPoint.parse(p.name)
        assert (back.name, back.topk, back.rollouts) == (p.name, p.topk, p.rollouts)
    assert SearchPoint.parse("cem-N800-I2-k50-cold") == PAPER_POINT
    for bad in ("cem-N64-I2-cold", "mppi-N64-I2-k8-cold", "cem-N64-I2-k8", "adam-N1-I1-k1-cold", "cem-N0-I2-k1-cold"):
        with pytest.raises(ConfigError, match="search point"):
            SearchPoint.parse(bad)


def test_reference_with_fewer_runs_is_paired_on_the_runs_it_has(point_env, tmp_path, monkeypatch):
    model = AnalyticWorldModel(views=("side", "wrist"))
    monkeypatch.setattr(runner, "load_entry_model", lambda entry, device="cpu": model)
    cheap, ref = SearchPoint("cem", 2, 1, False, 0.5), SearchPoint("cem", 16, 2, False, 0.25)
    summary = run_search(
        "analytic",
        tmp_path,
        {"reach": ["t0", "t1"], "angled_reach": ["t0"]},
        [cheap, ref],
        runs={"reach": 3, "angled_reach": 2},
        base_plan=PlanConfig(temperature=0.1, chunk_size=64),
        views=["side", "wrist"],
        image_size=None,
        reference=ref,
        reference_runs=1,
        progress=False,
    )
    # cheap: 2 cases x 3 runs + 1 case x 2 runs; the reference: one run of each case
    assert len(point_env.resets) == (2 * 3 + 1 * 2) + (2 + 1)
    for suite, n_cases, n in (("reach", 2, 3), ("angled_reach", 1, 2)):
        rows = {r["point"]: r for r in summary["suites"][suite]["rows"]}
        assert rows[cheap.name]["runs"] == n_cases * n and rows[ref.name]["runs"] == n_cases
        vs = rows[cheap.name]["vs_reference"]
        recs = {
            name: [
                json.loads(run_path(tmp_path / suite, name, t, 0).read_text())["success"]
                for t in ["t0", "t1"][:n_cases]
            ]
            for name in (cheap.name, ref.name)
        }
        assert vs["pairs"] == n_cases  # run 0 of each case, the runs both points have
        assert vs["only_a"] == sum(a and not b for a, b in zip(recs[cheap.name], recs[ref.name]))
        assert vs["only_b"] == sum(b and not a for a, b in zip(recs[cheap.name], recs[ref.name]))
    assert json.loads((tmp_path / "search.json").read_text())["runs_per_case"] == {"reach": 3, "angled_reach": 2}
    with pytest.raises(ConfigError, match="runs"):
        run_search(
            "analytic", tmp_path, {"reach": ["t0"]}, [ref], runs=0, base_plan=PlanConfig(),
            views=["side"], image_size=None, reference=ref,
        )  # fmt: skip


def test_command_line_runs_the_named_points_over_the_checkpoints_plan(point_env, tmp_path, monkeypatch, capsys):
    from duetwm import config as config_mod
    from duetwm.eval.search import main
    from duetwm.train import checkpoint

    cfg = config_mod.load_config("study-duet")
    calls = []
    monkeypatch.setattr(
        checkpoint, "load_world_model", lambda run, device="cpu", with_encoder=True: calls.append(run) or (None, cfg)
    )
    model = AnalyticWorldModel(views=("side", "wrist"))
    monkeypatch.setattr(runner, "load_entry_model", lambda entry, device="cpu": model)
    argv = ["--checkpoint", "RUN", "--out", str(tmp_path), "--suites", "reach", "--tasks", "reach_apple"]
    argv += ["--point", "cem-N8-I1-k2-cold", "--point", "mppi-N8-I1-warm", "--runs", "2", "--reference-runs", "1"]
    summary = main([*argv, "--max-steps", "3", "--workers", "1"])
    assert calls == ["RUN"]
    rows = {r["point"]: r for r in summary["suites"]["reach"]["rows"]}
    assert set(rows) == {"cem-N8-I1-k2-cold", "mppi-N8-I1-warm", PAPER_POINT.name}  # the reference is added
    assert rows[PAPER_POINT.name]["runs"] == 1 and rows["cem-N8-I1-k2-cold"]["runs"] == 2
    saved = json.loads((tmp_path / "reach" / "eval_config.json").read_text())
    plans = {e["name"]: e["plan"] for e in saved["entries"]}
    assert plans["mppi-N8-I1-warm"]["init_std"] == list(cfg.plan.init_std)  # over the checkpoint's own plan
    assert saved["max_steps"] == 3 and "## reach" in capsys.readouterr().out
    assert saved["task_indices"] == [suite_tasks("reach").index("reach_apple")]  # the suite's seeds
    with pytest.raises(ConfigError, match="one value or one per suite"):
        main([*argv[:6], "--runs", "1", "2", "3"])
    with pytest.raises(ConfigError, match="search point"):
        main([*argv[:6], "--point", "cem-N8-I1-cold"])
