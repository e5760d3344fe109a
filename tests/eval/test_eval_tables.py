"""Paper-style tables and metrics from known per-run results."""

import math

import pytest

from duetwm.eval import tables


def _rec(task, success, fpe_m, fae_deg, stages=None):
    return {
        "task": task,
        "success": success,
        "final_position_error": fpe_m,
        "final_orientation_error": fae_deg,
        "stages": stages or {},
    }


def test_summarize_known_numbers():
    recs = [
        _rec("a", True, 0.02, 10.0),
        _rec("a", False, 0.10, 30.0),
        _rec("b", True, 0.03, 20.0),
        _rec("b", True, 0.05, 20.0),
    ]
    m = tables.summarize(recs)
    assert m["runs"] == 4 and m["sr"] == pytest.approx(75.0)
    assert m["fpe_mean"] == pytest.approx(5.0) and m["fpe_std"] == pytest.approx(math.sqrt((9 + 25 + 4 + 0) / 4))
    assert m["fae_mean"] == pytest.approx(20.0) and m["fae_std"] == pytest.approx(math.sqrt(50))


def test_held_counts_the_runs_that_end_within_their_tolerances():
    # SR latches at the first arrival; Held is the pose a run ends in (reach: 5 cm; angled reach: 5 cm, 12 deg)
    recs = [
        _rec("reach_milk", True, 0.02, 90.0),  # reach has no orientation tolerance
        _rec("reach_milk/bg=wood", True, 0.20, 0.0),  # arrived, then drifted away
        _rec("angled_down_cw", True, 0.03, 11.0),
        _rec("angled_down_cw", True, 0.03, 13.0),  # within 5 cm, but turned too far at the end
    ]
    assert [tables.held_at_end(r) for r in recs] == [True, False, True, False]
    m = tables.summarize(recs)
    assert (m["sr"], m["held"]) == (100.0, 50.0)
    assert tables.held_at_end({**recs[0], "unstable_step": 7}) is False
    assert tables.held_at_end(_rec("lift_cube_cw", True, 0.0, 0.0)) is None  # lift's last stage needs the object
    assert math.isnan(tables.summarize([recs[0], _rec("lift_cube_cw", True, 0.0, 0.0)])["held"])
    res = tables.aggregate({"DUET": recs})
    assert "| Held (%) ↑ |" in tables.markdown_tables(res) and "| 100.0% [51, 100] | 50.0% |" in tables.markdown_tables(
        res
    )


def test_aggregate_and_markdown_layout():
    recs = {
        "DUET": [
            _rec("reach_mug", True, 0.02, 5.0, {"reach": True, "grasp": True, "lift": False}),
            _rec("reach_can", False, 0.08, 15.0, {"reach": True, "grasp": False, "lift": False}),
        ],
        "zero": [_rec("reach_mug", False, 0.25, 0.0), _rec("reach_can", False, 0.35, 0.0)],
    }
    res = tables.aggregate(recs, {"DUET": {"views": ["side", "wrist"]}, "zero": {"views": []}})
    assert res["entries"]["DUET"]["tasks"]["reach_mug"]["sr"] == 100.0
    assert res["entries"]["DUET"]["overall"]["stage_sr"] == {"reach": 100.0, "grasp": 50.0, "lift": 0.0}
    md = tables.markdown_tables(res, title="Reach")
    lines = md.splitlines()
    assert lines[0] == "## Reach"
    header = lines[2]
    assert header.startswith(
        "| Side | Wrist | Predictor | Runs | SR (%) [95% CI] ↑ | FPE (cm) ↓ | FAE (°) ↓ | Unstable"
    )
    assert "grasp SR (%)" in header and "lift SR (%)" in header
    duet_row = next(line for line in lines if line.startswith("| ✓ | ✓ | DUET |"))
    assert "| 50.0% [9, 91] | 5.0 ± 3.0 | 10.0 ± 5.0 | 0 |" in duet_row  # 1 of 2: Wilson 9.5-90.5%
    zero_row = next(line for line in lines if "| zero |" in line)
    assert zero_row.startswith("| -- | -- | zero | 2 | 0.0% [0, 66] | 30.0 ± 5.0 |")
    assert "### DUET: per task" in md and "| reach_can | 1 | 0.0% | 8.0 ± 0.0 |" in md


def test_plot_writes_png(tmp_path):
    res = tables.aggregate({"m": [_rec("t1", True, 0.01, 1.0), _rec("t2", False, 0.2, 3.0)]})
    tables.plot(res, tmp_path / "p.png")
    assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"
