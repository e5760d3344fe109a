"""Load test of the openpi policy server: parallel loopback clients, requests/s, latency and time per stage.

Bounded in count (``--requests`` per client) and time (``--max-seconds`` per client count), loopback only.
The server runs in this process with the analytic world model (planning cost only) or, with
``--model tiny``, a tiny randomly initialised DUET checkpoint (EfficientNet-Lite0 encoding + predictor).

    python benchmarks/serve_load.py --clients 1 2 4 --requests 20
    python benchmarks/serve_load.py --model tiny --samples 32 --json serve_load.json

Clients start from DROID's home pose (``--start droid``, where DROID / RoboArena episodes start). From
robosuite's Panda home (``--start robosuite``) the wrist is folded: a turn of the hand about the base x
axis takes ~3 rad of joint motion per rad, so the random plans of an untrained model (up to 0.3 rad
per axis and planning step) need more than the filter's ``max_joint_step`` (0.15 rad per 15 Hz step,
about the Franka's joint speed limit) and are rejected as ``joint_step``: a set-up that measures refusals.

Prints one row per client count: requests/s, latency percentiles of all replies and of accepted ones,
the server's time per stage (``server_timing``: encode, plan, safety filter without IK, IK; means), the
reply statuses and the safety filter's rejection reasons; ``--json`` writes the same numbers.
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import websockets.sync.client as ws_client
from tqdm import tqdm

from duetwm.core import write_json
from duetwm.plan.config import PlanConfig
from duetwm.serve import codec
from duetwm.serve.config import SafetyConfig, ServeConfig
from duetwm.serve.openpi_server import OpenPIServer
from duetwm.serve.policy import TIMING_KEYS, Goal, Policy
from duetwm.serve.safety import DecisionLog
from duetwm.sim.kinematics import DROID_HOME_Q, HOME_Q, PandaKinematics

SIM_SAFETY = SafetyConfig(workspace_min=(0.2, -0.5, -0.15), workspace_max=(0.8, 0.5, 0.6), table_height=-0.15)
STARTS = {"droid": DROID_HOME_Q, "robosuite": HOME_Q}
STAGES = (*TIMING_KEYS, "infer_ms")


def build_policy(model_kind: str, samples: int, threads: int, image: int, start_q: np.ndarray, tmp: Path) -> Policy:
    cfg = ServeConfig(safety=SIM_SAFETY, planning_threads=threads, max_connections=64)
    plan = PlanConfig(
        samples=samples,
        topk=max(2, samples // 8),
        iterations=2,
        temperature=0.1,
        max_action=(0.06, 0.06, 0.06, 0.3, 0.3, 0.3, 1.0),
    )
    s0 = PandaKinematics().fk_state(start_q)
    goal_state = s0 + np.array([0.05, -0.05, 0.05, 0, 0, 0, 0])
    rng = np.random.default_rng(0)
    imgs = {v: rng.integers(0, 255, (image, image, 3), dtype=np.uint8) for v in ("side", "wrist")}
    log = DecisionLog(None, keep=1_000_000)  # in memory: the rejection reasons are counted per level
    if model_kind == "analytic":
        from duetwm.plan.analytic import AnalyticWorldModel

        return Policy(AnalyticWorldModel(), plan, cfg, goal=Goal(imgs, goal_state), decision_log=log, name="analytic")
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "serve"))
    from serve_helpers import write_tiny_checkpoint

    from duetwm.train.checkpoint import load_world_model

    model, _ = load_world_model(write_tiny_checkpoint(tmp / "run"))
    return Policy(model, plan, cfg, goal=Goal(imgs), decision_log=log, name="tiny")


def client_loop(port: int, n: int, deadline: float, image: int, start_q: np.ndarray, seed: int, out: list, bar) -> None:
    """One client: ``n`` requests near ``start_q``; appends ``(latency_s, status, server_timing)`` or an error."""
    rng = np.random.default_rng(seed)
    try:
        with ws_client.connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None) as conn:
            codec.unpackb(conn.recv())  # metadata
            for _ in range(n):
                if time.perf_counter() > deadline:
                    break
                req = {
                    "observation/exterior_image_1_left": rng.integers(0, 255, (image, image, 3), dtype=np.uint8),
                    "observation/wrist_image_left": rng.integers(0, 255, (image, image, 3), dtype=np.uint8),
                    "observation/joint_position": start_q + rng.normal(0, 0.01, 7),
                    "observation/gripper_position": np.array([0.0]),
                }
                t0 = time.perf_counter()
                conn.send(codec.packb(req))
                reply = conn.recv()
                latency = time.perf_counter() - t0
                if isinstance(reply, str):
                    out.append(("error", reply))
                    break
                msg = codec.unpackb(reply)
                out.append((latency, msg["status"], msg["server_timing"]))
                if msg["status"] == "stopped":  # what a robot client does: a new episode
                    conn.send(codec.packb({"endpoint": "reset"}))
                    conn.recv()
                bar.update(1)
    except Exception as e:  # counted, reported
        out.append(("error", repr(e)))


def _percentiles(seconds: list[float]) -> dict:
    ms = np.array(seconds) * 1000 if seconds else np.array([np.nan])
    return {f"p{q}_ms": float(np.percentile(ms, q)) for q in (50, 90, 99)}


def run_level(policy: Policy, port: int, clients: int, requests: int, max_seconds: float, image: int, start_q) -> dict:
    policy.log.records.clear()
    results: list[list] = [[] for _ in range(clients)]
    deadline = time.perf_counter() + max_seconds
    with tqdm(total=clients * requests, desc=f"{clients} client(s)", leave=False) as bar:
        threads = [
            threading.Thread(target=client_loop, args=(port, requests, deadline, image, start_q, i, results[i], bar))
            for i in range(clients)
        ]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join(max_seconds + 60)
        wall = time.perf_counter() - t0
    replies = [r for rs in results for r in rs if r[0] != "error"]
    errors = [r[1] for rs in results for r in rs if r[0] == "error"]
    planned = [r for r in replies if r[1] != "stopped"]  # a stopped episode's replies do not plan
    accepted = [r for r in replies if r[1] == "ok"]
    records = list(policy.log.records)
    return {
        "clients": clients,
        "requests": len(replies),
        "accepted": len(accepted),
        "errors": len(errors),
        "seconds": wall,
        "requests_per_s": len(replies) / wall,
        **_percentiles([r[0] for r in replies]),
        "accepted_latency": _percentiles([r[0] for r in accepted]),
        "server_timing_mean_ms": {k: float(np.mean([r[2][k] for r in planned])) if planned else None for k in STAGES},
        "statuses": dict(Counter(r[1] for r in replies)),
        "rejections": dict(Counter(rec["reason"] for rec in records if rec["decision"] == "reject")),
        "first_rejection": next((rec["detail"] for rec in records if rec["decision"] == "reject"), None),
        "first_error": errors[0] if errors else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--requests", type=int, default=20, help="requests per client (upper bound)")
    ap.add_argument("--max-seconds", type=float, default=60.0, help="time bound per client count")
    ap.add_argument("--model", choices=("analytic", "tiny"), default="analytic")
    ap.add_argument("--samples", type=int, default=64, help="CEM samples per iteration")
    ap.add_argument("--threads", type=int, default=2, help="server planning threads")
    ap.add_argument("--image", type=int, default=224, help="image side sent by the clients")
    ap.add_argument("--start", choices=sorted(STARTS), default="droid", help="joint pose the clients report")
    ap.add_argument("--warmup", type=int, default=5, help="unmeasured requests before the first level")
    ap.add_argument("--json", default=None, help="write the results here (JSON)")
    args = ap.parse_args()
    logging.getLogger("duetwm.serve").setLevel(logging.ERROR)  # the per-decision log lines
    start_q = STARTS[args.start]
    with tempfile.TemporaryDirectory() as tmp:
        policy = build_policy(args.model, args.samples, args.threads, args.image, start_q, Path(tmp))
        with OpenPIServer(policy, host="127.0.0.1", port=0) as server:
            if args.warmup:  # first-call costs (allocations, lazy imports) stay out of the numbers
                run_level(policy, server.port, 1, args.warmup, args.max_seconds, args.image, start_q)
            rows = [
                run_level(policy, server.port, c, args.requests, args.max_seconds, args.image, start_q)
                for c in args.clients
            ]
    base = rows[0]["requests_per_s"] or float("nan")
    print(
        f"serve load ({args.model} model, {args.samples} samples x 2 iterations, {args.threads} planning threads, "
        f"{args.image}px images, start {args.start}, cpu count {os.cpu_count()})"
    )
    print(
        "| clients | requests | accepted | errors | req/s | vs 1st | p50 ms | p90 ms | p99 ms | accepted p50 ms "
        "| encode ms | plan ms | safety ms | ik ms | statuses | rejections |"
    )
    print("| --- " * 16 + "|")
    for r in rows:
        r["throughput_ratio"] = r["requests_per_s"] / base
        t = r["server_timing_mean_ms"]
        stage = " | ".join("-" if t[k] is None else f"{t[k]:.1f}" for k in TIMING_KEYS)
        print(
            f"| {r['clients']} | {r['requests']} | {r['accepted']} | {r['errors']} | {r['requests_per_s']:.1f} | "
            f"{r['throughput_ratio']:.2f}x | {r['p50_ms']:.1f} | {r['p90_ms']:.1f} | {r['p99_ms']:.1f} | "
            f"{r['accepted_latency']['p50_ms']:.1f} | {stage} | {r['statuses']} | {r['rejections'] or '-'} |"
        )
    for r in rows:
        if r["accepted"] < 0.9 * r["requests"]:
            print(
                f"warning: {r['clients']} client(s): only {r['accepted']} of {r['requests']} plans accepted "
                f"(first rejection: {r['first_rejection']}); the latencies mix in holds and stops"
            )
    result = {
        "model": args.model,
        "samples": args.samples,
        "threads": args.threads,
        "image": args.image,
        "start": args.start,
        "rows": rows,
    }
    if args.json:
        write_json(args.json, result)


if __name__ == "__main__":
    main()
