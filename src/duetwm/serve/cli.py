"""``duet serve``: serve a trained world model + CEM planner to a robot (openpi websocket or VLAgents).

Examples::

    duet serve --checkpoint runs/duet --goal goals/reach_corner          # openpi protocol, 127.0.0.1:8000
    duet serve --checkpoint runs/duet --goal side.png wrist.png --host 0.0.0.0 --api-key "$KEY"
    duet serve --checkpoint runs/duet --goal goals/g1 --protocol vlagents --port 8080
    duet serve --demo --goal goals/with_state                            # DEMO: analytic model, no checkpoint

GOAL is a folder with ``side.png`` and ``wrist.png`` (``.jpg`` / ``.npy`` also work; the ``--demo``
model reads ``state.json`` instead) or two image files, side first. Without ``--goal`` clients send
the goal with their ``reset`` request.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from pathlib import Path

from duetwm.config import add_command, add_set_argument, plan_presets


def _serve_config(
    path: str | None, action_space: str | None, no_safety: bool, overrides: tuple[str, ...] = (), **fields
):
    """``ServeConfig`` from ``--config`` YAML and ``--set`` overrides, then the command-line fields that were given (not None)."""
    import yaml

    from duetwm.config import from_dict, merge, parse_overrides
    from duetwm.errors import ConfigError
    from duetwm.serve.config import ServeConfig

    data = {}
    if path is not None:
        try:
            data = yaml.safe_load(Path(path).read_text()) or {}
        except (OSError, yaml.YAMLError) as e:
            raise ConfigError(f"serve config {path}: {e}") from None
    cfg = from_dict(ServeConfig, merge(data, parse_overrides(overrides)), "serve")
    given = {k: v for k, v in {"action_space": action_space, **fields}.items() if v is not None}
    if given:
        cfg = replace(cfg, **given)
    if no_safety:
        cfg = replace(cfg, safety=replace(cfg.safety, enabled=False))
    return cfg


def run(args: argparse.Namespace) -> int:
    import logging

    from duetwm.errors import DuetError
    from duetwm.serve.policy import build_policy

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.demo:
        print(
            "duet serve: DEMO MODE - analytic world model from the robot state, not a trained model; "
            "never drive a real robot with it",
            file=sys.stderr,
        )
    serve_cfg = _serve_config(
        args.config,
        args.action_space,
        args.no_safety,
        args.overrides,
        chunk=args.chunk,
        client_resize=args.client_resize,
    )
    api_key = args.api_key or os.environ.get("DUET_API_KEY") or None
    if args.host not in ("127.0.0.1", "localhost", "::1") and api_key is None and args.protocol == "openpi":
        print(f"duet serve: warning: listening on {args.host} without an API key", file=sys.stderr)
    policy = build_policy(
        args.checkpoint,
        args.goal,
        demo=args.demo,
        serve_cfg=serve_cfg,
        plan=args.plan,
        plan_overrides=plan_flags(samples=args.samples, iterations=args.iterations, horizon=args.horizon),
        device=args.device,
        log_path=args.log,
        compile=args.compile,
    )
    if args.protocol == "openpi":
        from duetwm.serve.openpi_server import OpenPIServer

        server = OpenPIServer(policy, host=args.host, port=args.port, api_key=api_key)
        server.start(timeout=120)
        print(
            f"duet serve: openpi protocol on ws://{args.host}:{server.port} "
            f"(action space {serve_cfg.action_space}, safety {'on' if serve_cfg.safety.enabled else 'OFF'}, "
            f"decisions -> {args.log})",
            flush=True,
        )
        try:
            server.wait()
        finally:
            server.stop()
        return 0
    if api_key is not None:
        raise DuetError("--api-key is only supported by --protocol openpi (VLAgents has no authentication)")
    from duetwm.serve.vlagents_adapter import AGENT_NAME, DuetAgent, serve_vlagents

    # VLAgents / RCS default to Cartesian targets; joint targets only when asked for explicitly.
    if serve_cfg.action_space == "joint_velocity":
        raise DuetError(
            "--action-space joint_velocity is a DROID (openpi protocol) action space; VLAgents takes joint or eef"
        )
    action_mode = "joints" if args.action_space == "joint" else "xyzrpy"
    agent = DuetAgent(policy=policy, action_mode=action_mode)
    server = serve_vlagents(agent, host=args.host, port=args.port)
    print(
        f"duet serve: VLAgents agent '{AGENT_NAME}' on {args.host}:{server.port} (rpyc; trusted networks only)",
        flush=True,
    )
    try:
        server.start()
    finally:
        server.close()
    return 0


def plan_flags(**flags) -> dict:
    """The ``--samples/--iterations/--horizon`` flags given (``None``: not given) as plan fields.

    ``--samples`` also sets ``topk`` to an eighth of the samples (at most 50) so that it stays valid, and
    ``--horizon`` sets ``execute`` to 1."""
    given = {k: v for k, v in flags.items() if v is not None}
    if "samples" in given:
        given["topk"] = max(1, min(given["samples"] // 8, 50))
    if "horizon" in given:
        given["execute"] = 1
    return given


def add_parser(subparsers) -> None:
    summary = "serve the planner to a robot (openpi websocket protocol or VLAgents)"
    p = add_command(subparsers, "serve", run, help=summary, description=__doc__, raw=True)
    p.add_argument("--checkpoint", metavar="RUN", help="training run directory or checkpoint directory")
    p.add_argument(
        "--goal", nargs="+", metavar="GOAL", help="goal folder (side.png + wrist.png) or two image files SIDE WRIST"
    )
    p.add_argument("--protocol", choices=("openpi", "vlagents"), default="openpi")
    p.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="TCP port (0 = pick a free one)")
    p.add_argument("--api-key", default=None, help="require 'Authorization: Api-Key KEY' (default: $DUET_API_KEY)")
    p.add_argument(
        "--action-space",
        choices=("joint", "joint_velocity", "eef"),
        default=None,
        help="joint = 7 joint positions + gripper (RoboArena); joint_velocity = DROID normalised joint "
        "velocities + gripper (openpi's DROID example); eef = duetwm end-effector deltas + gripper",
    )
    p.add_argument(
        "--chunk",
        type=int,
        default=None,
        help="actions per reply (default: 10 for joint_velocity, execute x control steps per planning step otherwise)",
    )
    p.add_argument(
        "--client-resize",
        choices=("pad", "squash", "none"),
        default=None,
        help="how the client resized its camera frames (openpi DROID example: pad; RoboArena: squash); undone "
        "before the model's own data.resize",
    )
    p.add_argument("--config", metavar="YAML", help="serve settings (ServeConfig fields, safety: section)")
    p.add_argument(
        "--plan",
        default="realtime",
        choices=["checkpoint", *plan_presets()],
        help="planner preset laid over the checkpoint's plan config (default realtime: the cheapest search that "
        "planned as well as the paper's on the CPU study, docs/performance.md); checkpoint: its own settings",
    )
    p.add_argument("--samples", type=int, default=None, help="CEM samples per iteration (paper hardware: 500)")
    p.add_argument("--iterations", type=int, default=None, help="CEM iterations (paper hardware: 1)")
    p.add_argument("--horizon", type=int, default=None, help="planning horizon H")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1)")
    p.add_argument(
        "--compile",
        action="store_const",
        const="inductor",
        default=None,
        help="plan with torch.compile (8-17%% less time per step on a 2-core CPU, docs/performance.md); compiles at "
        "start-up with one planning step (5-15 s)",
    )
    add_set_argument(p, "safety.max_translation_per_step=0.03")  # ServeConfig fields
    p.add_argument(
        "--log",
        default="duet-serve-decisions.jsonl",
        metavar="JSONL",
        help="where every planning / safety decision is appended (JSON lines)",
    )
    p.add_argument(
        "--no-safety",
        action="store_true",
        help="disable the safety filter (simulation only; IK is still checked for joint output)",
    )
    p.add_argument(
        "--demo",
        action="store_true",
        help="DEMO ONLY: analytic world model from the robot state, no checkpoint; for testing clients",
    )
