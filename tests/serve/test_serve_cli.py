"""`duet serve` argument handling, serve-config loading and goal files (no server started here)."""

import numpy as np
import pytest
from serve_helpers import home_state, write_goal_dir

from duetwm.cli import build_parser
from duetwm.config import plan_preset_fields
from duetwm.errors import ConfigError, DuetError
from duetwm.serve.cli import _serve_config, plan_flags
from duetwm.serve.policy import build_policy, load_goal


def test_parser_defaults_and_choices():
    args = build_parser().parse_args(["serve", "--checkpoint", "runs/x", "--goal", "g"])
    assert (args.protocol, args.host, args.port, args.api_key, args.demo) == ("openpi", "127.0.0.1", 8000, None, False)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["serve", "--protocol", "grpc"])


def test_serve_config_from_yaml(tmp_path):
    p = tmp_path / "serve.yaml"
    p.write_text("action_space: eef\nsafety:\n  table_height: 0.05\n  max_consecutive_unsafe: 5\n")
    cfg = _serve_config(str(p), None, False)
    assert cfg.action_space == "eef" and cfg.safety.table_height == 0.05 and cfg.safety.max_consecutive_unsafe == 5
    assert _serve_config(str(p), "joint", True).action_space == "joint"
    assert _serve_config(str(p), None, True).safety.enabled is False
    p.write_text("safety:\n  workspace_max: [0.1, 0.1]\n")
    with pytest.raises(ConfigError, match="workspace_max"):
        _serve_config(str(p), None, False)
    p.write_text("bogus_field: 1\n")
    with pytest.raises(ConfigError, match="bogus_field"):
        _serve_config(str(p), None, False)


def test_goal_files(tmp_path):
    folder = write_goal_dir(tmp_path / "g", state=home_state())
    goal = load_goal([str(folder)])
    assert goal.images["side"].shape == (64, 64, 3) and goal.state.shape == (7,)
    pair = load_goal([str(folder / "side.png"), str(folder / "wrist.png")])
    np.testing.assert_array_equal(pair.images["wrist"], goal.images["wrist"])
    (folder / "wrist.png").unlink()
    with pytest.raises(DuetError, match="wrist.png"):
        load_goal([str(folder)])
    assert "side" in load_goal([str(folder)], views=("side",)).images  # a side-only model needs no wrist goal
    with pytest.raises(DuetError, match="folder or two image files"):
        load_goal(["a", "b", "c"])
    (folder / "side.png").write_bytes(b"not a png")
    with pytest.raises(DuetError, match="cannot be read"):
        load_goal([str(folder / "side.png"), str(folder / "side.png")])


def test_demo_policy_is_marked_and_needs_a_goal_state(tmp_path):
    policy = build_policy(goal=[str(write_goal_dir(tmp_path / "g", state=home_state()))], demo=True)
    assert policy.metadata()["model"].startswith("DEMO") and policy.metadata()["has_goal"]
    with pytest.raises(DuetError, match="goal state"):
        build_policy(goal=[str(write_goal_dir(tmp_path / "nostate"))], demo=True)
    with pytest.raises(DuetError, match="--checkpoint"):
        build_policy(goal=None)
    with pytest.raises(DuetError, match="--compile needs a trained --checkpoint"):
        build_policy(goal=[str(write_goal_dir(tmp_path / "g", state=home_state()))], demo=True, compile="inductor")


def test_velocity_chunk_and_client_resize_options():
    args = build_parser().parse_args(
        ["serve", "--demo", "--action-space", "joint_velocity", "--chunk", "12", "--client-resize", "pad"]
    )
    cfg = _serve_config(None, args.action_space, False, chunk=args.chunk, client_resize=args.client_resize)
    assert (cfg.action_space, cfg.chunk, cfg.client_resize) == ("joint_velocity", 12, "pad")
    assert _serve_config(None, None, False, chunk=None).chunk is None  # not given: the YAML / default stays
    with pytest.raises(ConfigError, match="serve.chunk"):
        _serve_config(None, None, False, chunk=0)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["serve", "--client-resize", "crop"])


def test_plan_preset_is_laid_over_the_models_own_plan(tmp_path):
    assert build_parser().parse_args(["serve", "--demo"]).plan == "realtime"  # the serving default
    search = {"optimizer", "samples", "topk", "iterations", "warm_start"}
    realtime = plan_preset_fields("realtime")
    assert realtime and set(realtime) <= search  # search size only: the model keeps its std and bounds
    goal = [str(write_goal_dir(tmp_path / "g", state=home_state()))]
    base = build_policy(goal=goal, demo=True, plan="checkpoint").plan_cfg
    served = build_policy(goal=goal, demo=True).plan_cfg
    for key in search:
        assert getattr(served, key) == realtime.get(key, getattr(base, key))
    assert (served.init_std, served.temperature, served.max_action) == (
        base.init_std,
        base.temperature,
        base.max_action,
    )
    hardware = build_policy(goal=goal, demo=True, plan="paper-hardware").plan_cfg
    assert (hardware.samples, hardware.iterations, hardware.temperature) == (500, 1, base.temperature)
    # flags win over the preset; --samples keeps top-k valid, --horizon executes one step
    flags = plan_flags(samples=40, iterations=None, horizon=3)
    assert flags == {"samples": 40, "topk": 5, "horizon": 3, "execute": 1}
    both = build_policy(goal=goal, demo=True, plan_overrides=flags).plan_cfg
    assert (both.samples, both.topk, both.horizon, both.iterations) == (
        40,
        5,
        3,
        realtime.get("iterations", base.iterations),
    )
    with pytest.raises(SystemExit):
        build_parser().parse_args(["serve", "--demo", "--plan", "fastest"])
    with pytest.raises(ConfigError, match="fastest"):
        build_policy(goal=goal, demo=True, plan="fastest")
