"""Load test of the openpi policy server: parallel loopback clients, requests/s and latency percentiles.

Bounded in count (``--requests`` per client) and time (``--max-seconds`` per client count), loopback only.
The server runs in this process with the analytic world model (planning cost only) or, with
``--model tiny``, a tiny randomly initialised DUET checkpoint (EfficientNet-Lite0 encoding + predictor).

    python benchmarks/serve_load.py --clients 1 2 4 --requests 20
    python benchmarks/serve_load.py --model tiny --samples 32 --json serve_load.json

Prints one row per client count (requests/s, p50/p90/p99 latency in ms, throughput relative to one
client) and writes the same numbers as JSON (``--json``).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import websockets.sync.client as ws_client
from tqdm import tqdm

from duetwm.plan.config import PlanConfig
from duetwm.serve import codec
from duetwm.serve.config import SafetyConfig, ServeConfig
from duetwm.serve.openpi_server import OpenPIServer
from duetwm.serve.policy import Goal, Policy
from duetwm.sim.kinematics import HOME_Q, PandaKinematics

SIM_SAFETY = SafetyConfig(workspace_min=(0.2, -0.5, -0.15), workspace_max=(0.8, 0.5, 0.6), table_height=-0.15)


def build_policy(model_kind: str, samples: int, threads: int, image: int, tmp: Path) -> Policy:
    cfg = ServeConfig(safety=SIM_SAFETY, planning_threads=threads, max_connections=64)
    plan = PlanConfig(
        samples=samples,
        topk=max(2, samples // 8),
        iterations=2,
        temperature=0.1,
        max_action=(0.06, 0.06, 0.06, 0.3, 0.3, 0.3, 1.0),
    )
    s0 = PandaKinematics().fk_state(HOME_Q)
    goal_state = s0 + np.array([0.05, -0.05, 0.05, 0, 0, 0, 0])
    rng = np.random.default_rng(0)
    imgs = {v: rng.integers(0, 255, (image, image, 3), dtype=np.uint8) for v in ("side", "wrist")}
    if model_kind == "analytic":
        from duetwm.plan.analytic import AnalyticWorldModel

        return Policy(AnalyticWorldModel(), plan, cfg, goal=Goal(imgs, goal_state), name="analytic")
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "serve"))
    from serve_helpers import write_tiny_checkpoint

    from duetwm.train.checkpoint import load_world_model

    model, _ = load_world_model(write_tiny_checkpoint(tmp / "run"))
    return Policy(model, plan, cfg, goal=Goal(imgs), name="tiny")


def client_loop(
    port: int, n: int, deadline: float, image: int, seed: int, lat: list, errors: list, statuses: dict, bar
) -> None:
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
                    "observation/joint_position": HOME_Q + rng.normal(0, 0.01, 7),
                    "observation/gripper_position": np.array([0.0]),
                }
                t0 = time.perf_counter()
                conn.send(codec.packb(req))
                reply = conn.recv()
                lat.append(time.perf_counter() - t0)
                if isinstance(reply, str):
                    errors.append(reply)
                    break
                status = codec.unpackb(reply)["status"]
                statuses[status] = statuses.get(status, 0) + 1
                if status == "stopped":  # what a robot client does: a new episode
                    conn.send(codec.packb({"endpoint": "reset"}))
                    conn.recv()
                bar.update(1)
    except Exception as e:  # counted, reported
        errors.append(repr(e))


def run_level(port: int, clients: int, requests: int, max_seconds: float, image: int) -> dict:
    lat: list[float] = []
    errors: list[str] = []
    statuses: dict[str, int] = {}
    deadline = time.perf_counter() + max_seconds
    with tqdm(total=clients * requests, desc=f"{clients} client(s)", leave=False) as bar:
        threads = [
            threading.Thread(target=client_loop, args=(port, requests, deadline, image, i, lat, errors, statuses, bar))
            for i in range(clients)
        ]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join(max_seconds + 60)
        wall = time.perf_counter() - t0
    ms = np.array(lat) * 1000 if lat else np.array([np.nan])
    return {
        "clients": clients,
        "requests": len(lat),
        "errors": len(errors),
        "seconds": wall,
        "requests_per_s": len(lat) / wall,
        "p50_ms": float(np.percentile(ms, 50)),
        "p90_ms": float(np.percentile(ms, 90)),
        "p99_ms": float(np.percentile(ms, 99)),
        "statuses": statuses,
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
    ap.add_argument("--warmup", type=int, default=5, help="unmeasured requests before the first level")
    ap.add_argument("--json", default=None, help="write the results here (JSON)")
    args = ap.parse_args()
    logging.getLogger("duetwm.serve").setLevel(logging.ERROR)  # the per-decision log lines
    with tempfile.TemporaryDirectory() as tmp:
        policy = build_policy(args.model, args.samples, args.threads, args.image, Path(tmp))
        with OpenPIServer(policy, host="127.0.0.1", port=0) as server:
            if args.warmup:  # first-call costs (allocations, lazy imports) stay out of the numbers
                run_level(server.port, 1, args.warmup, args.max_seconds, args.image)
            rows = [run_level(server.port, c, args.requests, args.max_seconds, args.image) for c in args.clients]
    base = rows[0]["requests_per_s"] or float("nan")
    print(
        f"serve load ({args.model} model, {args.samples} samples x 2 iterations, {args.threads} planning threads, "
        f"{args.image}px images, cpu count {os.cpu_count()})"
    )
    print("| clients | requests | errors | req/s | vs 1st | p50 ms | p90 ms | p99 ms | statuses |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        r["throughput_ratio"] = r["requests_per_s"] / base
        print(
            f"| {r['clients']} | {r['requests']} | {r['errors']} | {r['requests_per_s']:.1f} | "
            f"{r['throughput_ratio']:.2f}x | {r['p50_ms']:.1f} | {r['p90_ms']:.1f} | {r['p99_ms']:.1f} | "
            f"{r['statuses']} |"
        )
    result = {"model": args.model, "samples": args.samples, "threads": args.threads, "image": args.image, "rows": rows}
    if args.json:
        tmp_path = Path(args.json).with_suffix(".tmp")
        tmp_path.write_text(json.dumps(result, indent=2))
        os.replace(tmp_path, args.json)


if __name__ == "__main__":
    main()
