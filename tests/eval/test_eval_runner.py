"""``duet eval`` job bookkeeping: shared seeds, sharding, resumability, result files."""

import json
import time
from pathlib import Path

import pytest

from duetwm.errors import ConfigError, DataError
from duetwm.eval import runner
from duetwm.eval.runner import Entry, build_jobs, evaluate, parse_shard
from duetwm.eval.tables import run_path
from duetwm.plan.config import PlanConfig


def _entries():
    return [Entry("zero", "zero"), Entry("random", "random", plan=PlanConfig()), Entry("oracle", "oracle")]


def test_parse_shard_and_bad_values():
    assert parse_shard(None) == (0, 1) and parse_shard("2/4") == (2, 4)
    for bad in ("4/4", "x/2", "1", "-1/3"):
        with pytest.raises(ConfigError, match="--shard"):
            parse_shard(bad)


def test_jobs_share_seeds_across_entries_and_shards_partition():
    jobs = build_jobs(_entries(), ["t0", "t1"], runs=3, seed=10)
    seeds = {(j["task"], j["run"]): set() for j in jobs}
    for j in jobs:
        seeds[(j["task"], j["run"])].add(j["seed"])
    assert all(len(s) == 1 for s in seeds.values())  # same seed for every entry
    assert len({next(iter(s)) for s in seeds.values()}) == 6  # different runs, different seeds
    shards = [build_jobs(_entries(), ["t0", "t1"], 3, 10, (i, 4)) for i in range(4)]
    keys = sorted((j["entry"], j["task"], j["run"]) for s in shards for j in s)
    assert keys == sorted((j["entry"], j["task"], j["run"]) for j in jobs)


def test_evaluate_resumes_and_aggregates(point_env, tmp_path):
    res = evaluate(_entries(), ["t0", "t1"], runs=2, seed=0, out=tmp_path, progress=False)
    assert res["complete"] and len(point_env.resets) == 12
    assert (tmp_path / "results.md").read_text().count("| zero |") == 1
    assert (tmp_path / "results.png").is_file()
    ent = res["entries"]
    assert ent["oracle"]["overall"]["sr"] == 100.0 and ent["zero"]["overall"]["sr"] < 100.0
    assert ent["oracle"]["overall"]["fpe_mean"] < ent["zero"]["overall"]["fpe_mean"]
    rec = json.loads(run_path(tmp_path, "zero", "t1", 1).read_text())
    assert rec["seed"] == runner.run_seed(0, 1, 1) and len(rec["log"]) == point_env.episode_steps
    # resumable: nothing is re-run; a deleted run is redone alone
    point_env.resets.clear()
    evaluate(_entries(), ["t0", "t1"], runs=2, seed=0, out=tmp_path, progress=False)
    assert point_env.resets == []
    run_path(tmp_path, "random", "t0", 1).unlink()
    evaluate(_entries(), ["t0", "t1"], runs=2, seed=0, out=tmp_path, progress=False)
    assert point_env.resets == [("t0", runner.run_seed(0, 0, 1))]


def test_sharded_runs_fill_one_results_dir(point_env, tmp_path):
    r0 = evaluate(_entries(), ["t0"], runs=3, seed=5, out=tmp_path, shard=(0, 2), progress=False)
    assert not r0["complete"] and "Incomplete" in (tmp_path / "results.md").read_text()
    r1 = evaluate(_entries(), ["t0"], runs=3, seed=5, out=tmp_path, shard=(1, 2), progress=False)
    assert r1["complete"] and all(e["overall"]["runs"] == 3 for e in r1["entries"].values())


def test_separate_calls_into_one_directory_share_one_table(point_env, tmp_path):
    # duet eval --name A ...; duet eval --name B ... --out same: the table holds both, each over its own runs
    evaluate([Entry("zero", "zero")], ["t0", "t1"], runs=2, seed=0, out=tmp_path, progress=False)
    res = evaluate([Entry("oracle", "oracle")], ["t0"], runs=1, seed=0, out=tmp_path, progress=False)
    ent = res["entries"]
    assert set(ent) == {"zero", "oracle"} and res["complete"]
    assert (ent["zero"]["overall"]["runs"], ent["oracle"]["overall"]["runs"]) == (4, 1)
    assert set(ent["zero"]["tasks"]) == {"t0", "t1"} and set(ent["oracle"]["tasks"]) == {"t0"}
    md = (tmp_path / "results.md").read_text()
    assert "| zero |" in md and "| oracle |" in md
    # an entry resumed with more runs is aggregated over them, the other keeps its own
    res = evaluate([Entry("oracle", "oracle")], ["t0"], runs=3, seed=0, out=tmp_path, progress=False)
    assert (res["entries"]["zero"]["overall"]["runs"], res["entries"]["oracle"]["overall"]["runs"]) == (4, 3)


def test_a_saved_cem_sim_entry_rebuilds_as_a_table_row():
    # a resumed study meets its cem-sim row in eval_config.json before evaluating it again
    from duetwm.encoders.config import EncoderConfig

    e = Entry("cem-sim", "cem-sim", views=["side", "wrist"], image_size=128, encoder=EncoderConfig())
    row = runner._saved_entry(json.loads(json.dumps(runner._entry_dict(e))))
    assert (row.name, row.planner, row.views, row.encoder) == ("cem-sim", "cem-sim", ["side", "wrist"], e.encoder)


def test_corrupt_run_file_is_named(point_env, tmp_path):
    evaluate([Entry("zero", "zero")], ["t0"], runs=1, seed=0, out=tmp_path, progress=False)
    p = run_path(tmp_path, "zero", "t0", 0)
    p.write_text("{not json")
    with pytest.raises(DataError, match="run0000.json"):
        evaluate([Entry("zero", "zero")], ["t0"], runs=1, seed=0, out=tmp_path, progress=False)


def test_resume_with_different_settings_is_refused(point_env, tmp_path):
    evaluate([Entry("zero", "zero")], ["t0"], runs=1, seed=0, out=tmp_path, progress=False, max_steps=3)
    with pytest.raises(ConfigError, match="max_steps"):
        evaluate([Entry("zero", "zero")], ["t0"], runs=1, seed=0, out=tmp_path, progress=False, max_steps=5)
    with pytest.raises(ConfigError, match="seed"):
        evaluate([Entry("zero", "zero")], ["t0"], runs=1, seed=1, out=tmp_path, progress=False, max_steps=3)
    with pytest.raises(ConfigError, match="'zero' resumes with a different plan"):
        evaluate(
            [Entry("zero", "zero", plan=PlanConfig(samples=10, topk=5))],
            ["t0"],
            runs=1,
            seed=0,
            out=tmp_path,
            progress=False,
            max_steps=3,
        )
    # adding an entry next to finished ones is fine, and both stay in the saved config
    evaluate([Entry("random", "random")], ["t0"], runs=1, seed=0, out=tmp_path, progress=False, max_steps=3)
    saved = json.loads((tmp_path / "eval_config.json").read_text())
    assert [e["name"] for e in saved["entries"]] == ["zero", "random"]


def test_task_subset_replays_the_suites_seeds_and_refuses_old_subset_seeds(point_env, tmp_path):
    whole = {j["task"]: j["seed"] for j in build_jobs(_entries()[:1], ["t0", "t1", "t2"], runs=1, seed=3)}
    sub = build_jobs(_entries()[:1], ["t2"], runs=1, seed=3, task_indices=[2])
    assert [j["seed"] for j in sub] == [whole["t2"]]
    with pytest.raises(ConfigError, match="task_indices"):
        build_jobs(_entries()[:1], ["t1", "t2"], runs=1, seed=3, task_indices=[2])
    evaluate([Entry("zero", "zero")], ["t1"], runs=1, seed=0, out=tmp_path, progress=False)  # t1 at position 0
    with pytest.raises(ConfigError, match=r"\['t1'\] resume with other seeds"):
        evaluate([Entry("zero", "zero")], ["t1"], runs=1, seed=0, out=tmp_path, progress=False, task_indices=[1])


def test_resume_accepts_runs_saved_before_a_plan_field_existed(point_env, tmp_path):
    evaluate([Entry("random", "random")], ["t0"], runs=1, seed=0, out=tmp_path, progress=False)
    path = tmp_path / "eval_config.json"
    saved = json.loads(path.read_text())
    del saved["entries"][0]["plan"]["select"]  # as written before plan.select was added
    path.write_text(json.dumps(saved))
    evaluate([Entry("random", "random")], ["t0"], runs=1, seed=0, out=tmp_path, progress=False)  # its default
    with pytest.raises(ConfigError, match="different plan"):
        evaluate([Entry("random", "random", plan=PlanConfig(select="best"))], ["t0"], runs=1, seed=0, out=tmp_path)


def test_joining_two_models_of_one_view_is_refused(monkeypatch):
    import duetwm.train.checkpoint

    class Wrist:
        views = ("wrist",)

    monkeypatch.setattr(duetwm.train.checkpoint, "load_world_model", lambda *a, **k: (Wrist(), None))
    with pytest.raises(ConfigError, match="two 'wrist' models"):
        runner.load_entry_model(Entry("w+w", "cem", checkpoints=["a", "b"]))


def _record_entries(args):
    """One shard: merges its own entries into eval_config.json, one at a time (a subprocess)."""
    out, shard, n, start = args
    from duetwm.eval.runner import record_eval_config

    while time.time() < start:  # every shard starts at the same moment
        time.sleep(0.001)
    for i in range(n):
        entry = {"name": f"s{shard}-e{i}", "planner": "oracle", "plan": {}, "image_size": 64}
        config = {"entries": [entry], "tasks": ["reach"], "runs": 1, "seed": 0, "shard": [shard, 4]}
        record_eval_config(Path(out), {**config, "max_steps": None, "stop_on_success": False})


def test_parallel_shards_keep_every_entry_of_eval_config(tmp_path):
    """Four shards merging into one eval_config.json at once lose no entry (the file lock)."""
    import concurrent.futures as cf
    import multiprocessing as mp

    n, start = 25, time.time() + 3.0
    with cf.ProcessPoolExecutor(4, mp_context=mp.get_context("spawn")) as pool:
        list(pool.map(_record_entries, [(str(tmp_path), k, n, start) for k in range(4)]))
    names = {e["name"] for e in json.loads((tmp_path / "eval_config.json").read_text())["entries"]}
    assert names == {f"s{k}-e{i}" for k in range(4) for i in range(n)}


@pytest.mark.parametrize(
    "mode, expected", [("none", []), ("first", ["run0000.mp4"]), ("all", ["run0000.mp4", "run0001.mp4"])]
)
def test_video_mode_picks_the_runs_that_get_an_mp4(point_env, tmp_path, mode, expected):
    evaluate([Entry("oracle", "oracle")], ["t0"], runs=2, seed=0, out=tmp_path, progress=False, video=mode, max_steps=3)
    folder = run_path(tmp_path, "oracle", "t0", 0).parent
    assert sorted(p.name for p in folder.glob("*.mp4")) == expected
    for name in expected:
        assert (folder / name).stat().st_size > 0
    with pytest.raises(ConfigError, match="video 'some'"):
        evaluate([Entry("oracle", "oracle")], ["t0"], runs=1, seed=0, out=tmp_path, progress=False, video="some")


def test_video_flag_parses_as_a_mode():
    from duetwm.cli import build_parser

    base = ["eval", "--suite", "reach", "--out", "x", "--planner", "zero"]
    assert build_parser().parse_args(base).video == "none"
    assert build_parser().parse_args([*base, "--video"]).video == "first"  # the earlier plain flag
    assert build_parser().parse_args([*base, "--video", "all"]).video == "all"
    with pytest.raises(SystemExit):
        build_parser().parse_args([*base, "--video", "some"])


class _Page:
    """Ids, links, videos and curves of an HTML page (``html.parser``)."""

    def __init__(self, text):
        from html.parser import HTMLParser

        self.ids, self.links, self.videos, self.curves, self.imgs = set(), [], [], [], []
        page = self

        class P(HTMLParser):
            def handle_starttag(self, tag, attrs):
                a = dict(attrs)
                if "id" in a:
                    page.ids.add(a["id"])
                if tag == "a" and a.get("href", "").startswith("#"):
                    page.links.append(a["href"][1:])
                if tag == "video":
                    page.videos.append(a["src"])
                if tag == "polyline":
                    page.curves.append(a["data-series"])
                if tag == "img":
                    page.imgs.append(a["src"])

        P().feed(text)


def test_report_links_every_row_to_its_episodes_with_videos_and_curves(point_env, tmp_path):
    evaluate(_entries(), ["t0", "t1"], runs=2, seed=0, out=tmp_path, progress=False, video="all", max_steps=3)
    page = _Page((tmp_path / "report.html").read_text())
    assert page.links and all(link in page.ids for link in page.links)  # no dangling anchors
    assert len(page.links) == 3 + 3 * 2  # overall rows + per-task rows
    assert len(page.videos) == 3 * 2 * 2 and all((tmp_path / v).is_file() for v in page.videos)
    assert page.imgs == ["results.png"]
    assert page.curves == ["position error (cm)"] * 12  # the baselines plan nothing: no cost curve
    evaluate(_entries(), ["t0"], runs=1, seed=0, out=tmp_path / "b", progress=False, max_steps=3)
    assert _Page((tmp_path / "b" / "report.html").read_text()).videos == []  # --video none (default)


def test_cost_curve_scales_each_series_to_the_plot():
    from duetwm.eval.report import _curve_svg

    log = [{"cost": c, "position_error": e} for c, e in ((1.0, 0.10), (0.5, 0.06), (0.25, 0.02))]
    svg = _curve_svg(log, width=124, height=124)
    page = _Page(svg)
    assert page.curves == ["cost", "position error (cm)"]
    cost_pts = svg.split('data-series="cost"')[1].split('points="')[1].split('"')[0].split()
    assert cost_pts == ["24.0,4.0", "72.0,68.0", "120.0,100.0"]  # highest cost at the top, lowest at the bottom
    assert "position error (cm): 2 .. 10" in svg
