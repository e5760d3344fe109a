"""How well does a frozen encoder's goal cost point the planner at the goal? A probe without planning.

For run 0 of every reach task (the suite's own seeds) the simulator renders both cameras at the goal
and at a set of anchor poses: the episode's start pose, and ``--anchors`` poses 4-20 cm from the goal
in random directions (orientation within 0.1 rad of the goal's). Around each anchor it renders
``--neighbours`` poses one planner step away, drawn as the study's planner draws its samples (std
3 cm / 0.1 rad / 0.2 gripper, clipped to the simulator's step limits). Each ``--block`` of
EfficientNet-Lite0 then encodes every image once, and each cost rule scores every pose against the goal:

- ``rho``: Spearman correlation of the cost with the true position error over all poses of a task;
- ``descent``: how often the lowest-cost neighbour of an anchor is closer to the goal than the anchor;
- ``gain``: how much closer it is (cm), against ``best``, the closest neighbour (what a perfect cost picks).

Rules: ``joint`` (the paper's eq. 7: both views' L1 summed), ``per_view`` (each view over its own cost at
the anchor, i.e. ``plan.normalization: per_view``), ``side`` and ``wrist`` alone. Rows are split by the
anchor's distance to the goal; ``start`` is the start pose (25-37 cm away).

    MUJOCO_GL=egl python scripts/cost_probe.py --size 128 --block 5 8 10 --out runs/cost_probe.json
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

BANDS = ((0.04, 0.08), (0.08, 0.12), (0.12, 0.16), (0.16, 0.25))


def render(size: int, anchors: int, neighbours: int, seed: int) -> dict:
    """Images and poses: per task the goal, then every anchor followed by its neighbours."""
    import torch

    from duetwm import geometry as G
    from duetwm.config import load_config
    from duetwm.eval.runner import run_seed
    from duetwm.sim import tasks as T
    from duetwm.sim.env import make_env

    plan = load_config("study-duet").plan  # one step drawn as the study's planner draws its samples
    step_std, step_max = np.array(plan.init_std), np.array(plan.max_action)
    rng = np.random.default_rng(seed)
    rec = {"side": [], "wrist": [], "pos": [], "task": [], "anchor": []}  # anchor: -1 goal, else its number

    def add(obs, t, a):
        for v in ("side", "wrist"):
            rec[v].append(obs[v])
        rec["pos"].append(obs["state"][:3])
        rec["task"].append(t)
        rec["anchor"].append(a)

    groups = []  # (task, anchor number, is_start, index of the anchor, indices of its neighbours)
    for t, case in enumerate(T.get_suite("reach")):
        env = make_env(case.task, image_size=size)
        obs = env.reset(seed=run_seed(0, t, 0))
        goal = env.goal_state.copy()
        add(env.goal_observation(), t, -1)
        poses = [obs["state"]]
        while len(poses) < anchors + 1:
            u = rng.normal(size=3)
            p = goal.copy()
            p[:3] = np.clip(
                goal[:3] + rng.uniform(0.04, 0.20) * u / np.linalg.norm(u), T.WORKSPACE_LOW, T.WORKSPACE_HIGH
            )
            p[3:6] = goal[3:6] + rng.normal(0, 0.1, 3)
            if env.observe_at(p) is not None:
                poses.append(p)
        for a, p in enumerate(poses):
            o = obs if a == 0 else env.observe_at(p)
            ia = len(rec["task"])
            add(o, t, a)
            steps = np.clip(rng.normal(size=(neighbours, 7)) * step_std, -step_max, step_max)
            s0 = torch.tensor(o["state"], dtype=torch.float64).expand(neighbours, 7)
            ends = G.rollout_states(s0, torch.tensor(steps)[:, None])[:, -1].numpy()
            nb = []
            for e in ends:
                e[:3] = np.clip(e[:3], T.WORKSPACE_LOW, T.WORKSPACE_HIGH)
                nb.append(len(rec["task"]))
                add(env.observe_at(e) or o, t, a)
            groups.append((t, a, a == 0, ia, nb))
        env.close()
        print(f"rendered {case.task}", file=sys.stderr, flush=True)
    out = {k: np.stack(v) if k in ("side", "wrist", "pos") else np.array(v) for k, v in rec.items()}
    out["groups"] = groups
    return out


def view_costs(data: dict, size: int, block: int) -> dict[str, np.ndarray]:
    """Per view, every pose's L1 distance to its task's goal in layer-normalised features of ``block``
    (the planner's :func:`duetwm.plan.costs.view_costs`)."""
    import torch
    import torch.nn.functional as F

    from duetwm.encoders.build import build_encoder
    from duetwm.encoders.config import EncoderConfig
    from duetwm.plan import costs

    enc = build_encoder(EncoderConfig(image_size=size, block=block))
    feats = {}
    for v in ("side", "wrist"):
        f = enc.encode(torch.from_numpy(data[v]).permute(0, 3, 1, 2)).float()  # [N, P, D]
        feats[v] = F.layer_norm(f, (f.shape[-1],))
    out = {v: np.zeros(len(data["task"])) for v in feats}
    for i in np.flatnonzero(data["anchor"] == -1):  # each task's goal
        rows = np.flatnonzero(data["task"] == data["task"][i])
        for v, c in costs.view_costs(
            {v: f[rows] for v, f in feats.items()}, {v: f[i] for v, f in feats.items()}
        ).items():
            out[v][rows] = c.numpy()
    return out


def rule_costs(c: dict[str, np.ndarray], idx: list[int], anchor: int) -> dict[str, np.ndarray]:
    """Each rule's cost of the poses ``idx``, normalised at ``anchor`` as the planner normalises at its
    current pose (:func:`duetwm.plan.costs.combine`)."""
    import torch

    from duetwm.plan.costs import combine

    now = {v: torch.from_numpy(c[v][idx]) for v in ("side", "wrist")}
    base = {v: torch.tensor(c[v][anchor]) for v in ("side", "wrist")}
    return {
        "joint": combine(now, base, "joint").numpy(),
        "per_view": combine(now, base, "per_view").numpy(),
        "side": c["side"][idx],
        "wrist": c["wrist"][idx],
    }


def probe(data: dict, c: dict[str, np.ndarray]) -> dict:
    """The metrics of the module docstring, per rule and per distance band of the anchors."""
    from scipy.stats import spearmanr

    goal_pos = {int(t): data["pos"][i] for i, (t, a) in enumerate(zip(data["task"], data["anchor"])) if a == -1}
    dist = np.linalg.norm(data["pos"] - np.stack([goal_pos[int(t)] for t in data["task"]]), axis=1)
    out = {}
    for rule in ("joint", "per_view", "side", "wrist"):
        rhos = []
        for t in np.unique(data["task"]):
            m = np.flatnonzero((data["task"] == t) & (data["anchor"] >= 0))
            a0 = m[0]  # the start anchor: per_view needs one reference; ranks do not depend on it
            rhos.append(spearmanr(rule_costs(c, list(m), a0)[rule], dist[m])[0])
        rows = {}
        for band in ("start", *(f"{int(lo * 100)}-{int(hi * 100)} cm" for lo, hi in BANDS)):
            hit, gain, best = [], [], []
            for _t, _a, is_start, ia, nb in data["groups"]:
                d = dist[ia]
                if band == "start":
                    if not is_start:
                        continue
                else:
                    lo, hi = (float(x) / 100 for x in band.split(" ")[0].split("-"))
                    if is_start or not lo <= d < hi:
                        continue
                j = nb[int(np.argmin(rule_costs(c, nb, ia)[rule]))]
                hit.append(dist[j] < d)
                gain.append(100 * (d - dist[j]))
                best.append(100 * (d - dist[nb].min()))
            if not hit:
                continue
            rows[band] = {
                "anchors": len(hit),
                "descent": float(np.mean(hit)),
                "gain_cm": float(np.mean(gain)),
                "best_cm": float(np.mean(best)),
            }
        out[rule] = {"rho": float(np.nanmean(rhos)), "bands": rows}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=int, default=128, help="render and encoder input size (default 128)")
    p.add_argument("--block", type=int, nargs="+", default=[10], help="EfficientNet-Lite0 blocks, 5..10")
    p.add_argument("--anchors", type=int, default=12, help="anchors near the goal per task (default 12)")
    p.add_argument("--neighbours", type=int, default=16, help="one-step neighbours per anchor (default 16)")
    p.add_argument("--seed", type=int, default=123)
    p.add_argument("--out", required=True, help="JSON file for the results")
    args = p.parse_args()

    from duetwm.core import write_json

    data = render(args.size, args.anchors, args.neighbours, args.seed)
    result = {"size": args.size, "anchors": args.anchors, "neighbours": args.neighbours, "blocks": {}}
    for b in args.block:
        r = probe(data, view_costs(data, args.size, b))
        result["blocks"][str(b)] = r
        for rule, v in r.items():
            bands = " | ".join(
                f"{k}: {x['descent']:.2f} {x['gain_cm']:.1f}/{x['best_cm']:.1f}" for k, x in v["bands"].items()
            )
            print(f"block {b} {rule:8s} rho {v['rho']:.2f} | {bands}")
    write_json(args.out, result, indent=1)


if __name__ == "__main__":
    main()
