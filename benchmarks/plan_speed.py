"""Planning speed: one CEM planning step against this machine's matmul rate at the step's own shapes.

For each horizon (default H=1 and H=2) the benchmark

1. records every matrix product one planning step executes (``mm``/``addmm``/``bmm`` and the two
   products inside each ``scaled_dot_product_attention``, with their shapes and dtypes) under a
   ``TorchDispatchMode``: these are the FLOPs the step really runs (``executed_matmul_flops``);
2. times the step and the **reference**, interleaved: reference, step, reference, step, ..., reference
   (``--repeats`` steps, ``--repeats + 1`` references, each reference before and after a step). The
   reference runs exactly the recorded products alone (same shapes, same dtype, same thread count,
   each product timed as the best of ``--inner`` calls), so ``fraction_of_matmul_rate`` =
   (best reference time) / (best step time) is the share of this machine's matmul rate, at these shapes,
   that the whole step achieves; the spread of both over the repeats is reported;
3. compares the plan with the naive rollout's (``rollout_naive``: every earlier frame recomputed, views
   one after the other; same seed, so the same search): ``plans_match`` and ``speedup_vs_naive``, and
   one batch of candidates' costs under both (``costs_vs_naive``: a plan can part on a near-tie);
4. profiles one step with ``torch.profiler``: the top 5 ops by self time and a breakdown into attention,
   MLP, layer norms, cross-view blocks, embeddings/output maps, other predictor ops (RoPE, token
   concatenation, residuals), cost, sampling, CEM update, state propagation, and the rest (Python and
   dispatch overhead: step time not spent inside any op).

It also prints the FLOPs of one paper-configuration planning step (DUET-DINO: two 24x1024 heads, 196
patches, N=800, 2 iterations). ``--json`` prints one JSON object instead.

    python benchmarks/plan_speed.py                          # cpu-duet, random weights, N=128, I=2, H=1 and 2
    python benchmarks/plan_speed.py --json --horizons 2 --repeats 10
    python benchmarks/plan_speed.py --dtype bfloat16 --no-naive
    python benchmarks/plan_speed.py --compare eager,compile,compile-static-freeze --chunk-size 32

``--checkpoint RUN --cache CACHE`` plans with a trained model from its cache's first episode (first frame to
last) instead of random weights and latents, whose candidates' costs nearly tie.

``--compare`` times several variants (eager, ``torch.compile`` with or without static shapes and
freezing) in one process, interleaved with one reference, so their fractions are comparable on a host
whose speed drifts between runs.
"""

from __future__ import annotations

import argparse
import collections
import functools
import json
import statistics
import time

import torch
import torch.nn as nn
from torch.utils._python_dispatch import TorchDispatchMode

from duetwm.config import load_config
from duetwm.models.crossview import CrossView
from duetwm.models.predictor import MLP, ActionConditionedPredictor, Attention
from duetwm.models.world_model import build_world_model
from duetwm.plan.cem import CEMPlanner
from duetwm.plan.config import PlanConfig

aten = torch.ops.aten
SDPA_OPS = tuple(
    getattr(aten, name)
    for name in (
        "_scaled_dot_product_flash_attention_for_cpu",
        "_scaled_dot_product_attention_math",
        "_scaled_dot_product_flash_attention",
        "_scaled_dot_product_efficient_attention",
    )
    if hasattr(aten, name)
)


class NaiveRollout:
    """Planner-facing wrapper whose ``rollout`` is the model's naive reference rollout."""

    def __init__(self, model):
        self.model, self.views = model, model.views
        self.cost_normalization = model.cost_normalization

    def rollout(self, z0, s0, actions):
        return self.model.rollout_naive(z0, s0, actions)


# ----------------------------------------------------------------------------- the matmul reference


class MatmulRecorder(TorchDispatchMode):
    """Counts the matrix products run inside it, by kind, shape and dtype.

    Keys are ``("mm", M, K, N, dtype)`` (``mm`` and ``addmm``: ``[M, K] @ [K, N]``) and
    ``("bmm", B, M, K, N, dtype)`` (``bmm``, and the score and value products of a fused attention:
    ``[B*heads, L, E] @ [B*heads, E, S]`` and ``[B*heads, L, S] @ [B*heads, S, Ev]``).
    """

    def __init__(self):
        super().__init__()
        self.counts: collections.Counter = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        pkt = func.overloadpacket
        if pkt is aten.addmm:
            (M, K), N = args[1].shape, args[2].shape[1]
            self.counts[("mm", M, K, N, args[1].dtype)] += 1
        elif pkt is aten.mm:
            (M, K), N = args[0].shape, args[1].shape[1]
            self.counts[("mm", M, K, N, args[0].dtype)] += 1
        elif pkt in (aten.bmm, aten.baddbmm):
            a, b = (args[0], args[1]) if pkt is aten.bmm else (args[1], args[2])
            (B, M, K), N = a.shape, b.shape[2]
            self.counts[("bmm", B, M, K, N, a.dtype)] += 1
        elif func.overloadpacket in SDPA_OPS:
            q, k, v = args[:3]
            BH = q.shape[:-2].numel()
            L, E, S, Ev = q.shape[-2], q.shape[-1], k.shape[-2], v.shape[-1]
            self.counts[("bmm", BH, L, E, S, q.dtype)] += 1
            self.counts[("bmm", BH, L, S, Ev, q.dtype)] += 1
        return func(*args, **kwargs)


def product_flops(key) -> int:
    """FLOPs of one recorded product (2 per multiply-add)."""
    if key[0] == "mm":
        _, M, K, N, _ = key
        return 2 * M * K * N
    _, B, M, K, N, _ = key
    return 2 * B * M * K * N


class MatmulReference:
    """Times the recorded products alone: one :meth:`measure` runs each shape ``inner`` times (best kept)."""

    def __init__(self, counts: collections.Counter, inner: int = 3):
        g = torch.Generator().manual_seed(0)
        self.inner = inner
        self.items = []
        for key, count in sorted(counts.items(), key=lambda kv: -product_flops(kv[0]) * kv[1]):
            dtype = key[-1]
            if key[0] == "mm":  # as F.linear multiplies: x [M, K] @ weight.T, weight [N, K]; no bias (pure product)
                _, M, K, N, _ = key
                x, w = (torch.randn(s, generator=g).to(dtype) for s in ((M, K), (N, K)))
                fn = lambda x=x, w=w: torch.mm(x, w.t())  # noqa: E731
            else:
                _, B, M, K, N, _ = key
                x, y = (torch.randn(s, generator=g).to(dtype) for s in ((B, M, K), (B, K, N)))
                fn = lambda x=x, y=y: torch.bmm(x, y)  # noqa: E731
            fn()  # warm-up (allocator, kernel selection)
            self.items.append((key, count, fn))
        self.flops = sum(product_flops(k) * c for k, c, _ in self.items)

    def measure(self) -> float:
        """Seconds for one pass over all recorded products at their counts (each the best of ``inner``)."""
        total = 0.0
        for _, count, fn in self.items:
            best = float("inf")
            for _ in range(self.inner):
                t0 = time.perf_counter()
                fn()
                best = min(best, time.perf_counter() - t0)
            total += count * best
        return total

    def shapes(self, top: int = 8) -> list[dict]:
        """The products that carry the most FLOPs (kind, shape, count, share of the FLOPs)."""
        return [
            {"op": k[0], "shape": list(k[1:-1]), "dtype": str(k[-1]).removeprefix("torch."), "count": c,
             "flop_share": product_flops(k) * c / self.flops}
            for k, c, _ in self.items[:top]
        ]  # fmt: skip


def square_matmul_rate(n: int = 1024, repeats: int = 10) -> float:
    """fp32 FLOP/s on ``n x n`` matrices (best of ``repeats``): the figure earlier versions used, for context."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best


def cpu_support() -> dict:
    """What torch reports about this CPU: its kernel capability level and native bf16 support."""
    out = {"capability": torch.backends.cpu.get_cpu_capability()}
    for name in ("avx512_bf16", "amx_tile", "amx_fp16"):  # private probes of torch.cpu (absent in older torch)
        probe = getattr(torch.cpu, f"_is_{name}_supported", None)
        out[name] = bool(probe()) if probe is not None else None
    out["mkldnn_bf16"] = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return out


def spread(xs: list[float]) -> dict:
    return {"min": min(xs), "median": statistics.median(xs), "max": max(xs), "n": len(xs)}


# ------------------------------------------------------------------------------------------ profile

# Model parts labelled in the profile: the first class a module is an instance of; the predictor's own
# linear maps (action/state/patch embeddings and the output map) are labelled ``embed_out``.
MODULE_LABELS = (
    (CrossView, "cross_view"),
    (Attention, "attention"),
    (MLP, "mlp"),
    (nn.LayerNorm, "layer_norm"),
    (ActionConditionedPredictor, "predictor_other"),
)
# Planner stages, labelled with torch.profiler.record_function in duetwm.plan and duetwm.models
PLAN_LABELS = {
    "plan/sample": "sampling",
    "plan/update": "cem_update",
    "plan/cost": "cost",
    "rollout/states": "state_propagation",
}


def _label_modules(model) -> list:
    """Forward hooks that wrap each labelled module's call in a ``record_function`` region."""
    labelled = [(m, next((name for cls, name in MODULE_LABELS if isinstance(m, cls)), None)) for m in model.modules()]
    for m in model.modules():
        if isinstance(m, ActionConditionedPredictor):
            labelled += [(lin, "embed_out") for lin in (m.action_embed, m.state_embed, m.patch_embed, m.out)]
    handles = []
    for m, label in labelled:
        if label is None:
            continue
        regions = []

        def pre(_m, _inp, label=label, regions=regions):
            rf = torch.profiler.record_function(f"model/{label}")
            rf.__enter__()
            regions.append(rf)

        def post(_m, _inp, _out, regions=regions):
            regions.pop().__exit__(None, None, None)

        handles += [m.register_forward_pre_hook(pre), m.register_forward_hook(post)]
    return handles


def profile_step(plan_fn, model, top: int = 5) -> dict:
    """``torch.profiler`` over one planning step: the top ops by self time and the time per part (the model's
    parts only where ``model`` is given: hooks on a compiled model's modules would make it recompile)."""
    handles = _label_modules(model) if model is not None else []
    try:
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            t0 = time.perf_counter()
            plan_fn()
            wall = time.perf_counter() - t0
    finally:
        for h in handles:
            h.remove()
    labels = {f"model/{name}" for _, name in MODULE_LABELS} | {"model/embed_out"} | set(PLAN_LABELS)
    parts: collections.Counter = collections.Counter()
    op_time = 0.0
    for ev in prof.events():
        if ev.name in labels:
            continue
        op_time += ev.self_cpu_time_total
        chain, p = [], ev.cpu_parent
        while p is not None:
            if p.name in labels:
                chain.append(p.name)
            p = p.cpu_parent
        if "model/cross_view" in chain:  # everything inside the cross-view blocks counts as cross-view
            part = "cross_view"
        elif chain:
            part = PLAN_LABELS.get(chain[0]) or chain[0].removeprefix("model/")
        else:
            part = "other_ops"
        parts[part] += ev.self_cpu_time_total
    wall_us = wall * 1e6
    parts["python_and_dispatch"] = max(0.0, wall_us - op_time)
    ops = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
    ops = [e for e in ops if e.key not in labels][:top]
    return {
        "profiled_seconds": wall,
        "parts": {k: {"seconds": v / 1e6, "share": v / wall_us} for k, v in parts.most_common()},
        "top_ops": [
            {
                "op": e.key,
                "calls": e.count,
                "self_seconds": e.self_cpu_time_total / 1e6,
                "share": e.self_cpu_time_total / wall_us,
            }
            for e in ops
        ],  # fmt: skip
    }


# ---------------------------------------------------------------------------------------- the runs


VARIANTS = ("eager", "compile", "compile-static", "compile-freeze", "compile-static-freeze")


def build_variant(eager, name: str):
    """The planning model of one ``--compare`` variant: ``eager`` or ``compile[-static][-freeze]``."""
    if name not in VARIANTS:
        raise SystemExit(f"--compare: unknown variant {name!r} (choose from {', '.join(VARIANTS)})")
    if name == "eager":
        return eager
    from duetwm.models.world_model import compile_rollout

    return compile_rollout(eager, dynamic=False if "static" in name else None, freeze="freeze" in name)


def compare_horizon(models: dict, eager, z, s, goal, args, H: int) -> dict:
    """Every variant of ``models`` ({name: model}) timed against one reference, interleaved in one process:
    reference, variant 1, variant 2, ..., reference, ... (``--repeats`` rounds), so that a host that slows
    down between runs slows every variant alike. Per variant: first call, step spread, both fractions."""
    step = Step(args, H, z, s, goal)
    first, steps, actions = {}, {n: [] for n in models}, {}
    for name, m in models.items():
        t0 = time.perf_counter()
        actions[name] = step(m).actions
        first[name] = time.perf_counter() - t0
    with MatmulRecorder() as rec:
        step(eager)
    ref = MatmulReference(rec.counts, inner=args.inner)
    ref_times = [ref.measure()]
    for _ in range(args.repeats):
        for name, m in models.items():
            t0 = time.perf_counter()
            step(m)
            steps[name].append(time.perf_counter() - t0)
        ref_times.append(ref.measure())
    t_ref, m_ref = min(ref_times), statistics.median(ref_times)
    eager_costs = step.first_costs(eager)
    out = {
        "horizon": H,
        "executed_matmul_flops": ref.flops,
        "matmul_flops_per_s": ref.flops / t_ref,
        "matmul_flops_per_s_spread": spread([ref.flops / t for t in ref_times]),
        "variants": {},
    }
    for name, ts in steps.items():
        out["variants"][name] = {
            "seconds_per_step": min(ts),
            "seconds_per_step_spread": spread(ts),
            "first_call_seconds": first[name],
            "fraction_of_matmul_rate": t_ref / min(ts),
            "fraction_of_matmul_rate_median": m_ref / statistics.median(ts),
            "plan_equals_eager": bool(torch.allclose(actions[name], actions["eager"], atol=1e-4))
            if "eager" in actions
            else None,
            # a plan can part from eager's on a near-tie: the costs say whether the rollouts agree
            "costs_vs_eager": cost_agreement(step.first_costs(models[name]), eager_costs, step.cfg.topk)
            if name != "eager"
            else None,
        }
    return out


def paper_step_flops(horizon: int = 1, samples: int = 800, iterations: int = 2) -> int:
    """FLOPs of one planning step of the paper configuration (counted on the meta device)."""
    cfg = load_config("paper-duet-dino")
    with torch.device("meta"):
        m = build_world_model(cfg.model, enc_dim=1280, patch_grid=(14, 14))
    return (samples * iterations + 2) * m.flops_per_rollout(horizon)


class Step:
    """The benchmark's planning step at horizon ``H``: one planner and one seed, so every call searches the
    same candidates, whatever rollout ``model`` it plans with."""

    def __init__(self, args, H: int, z, s, goal):
        self.cfg = PlanConfig(
            samples=args.samples,
            topk=min(16, args.samples),
            iterations=args.iterations,
            horizon=H,
            chunk_size=args.chunk_size,
            dtype=args.dtype,
        )
        self.planner = CEMPlanner(self.cfg)
        self.inputs = (z, s, goal)

    def __call__(self, model):
        return self.planner.plan(model, *self.inputs, torch.Generator().manual_seed(0))

    def first_costs(self, model) -> torch.Tensor:
        """The planning costs of the step's first batch of candidates (zero mean, the initial std, the step's
        seed) under ``model``'s rollout."""
        actions = self.planner.sample(*self.planner.start(), torch.Generator().manual_seed(0))
        return self.planner.cost(model, *self.inputs)(actions)[0]


def cost_agreement(fast: torch.Tensor, ref: torch.Tensor, k: int) -> dict:
    """How the first batch's costs under a fast rollout (``fast``) agree with a reference's (``ref``: the naive
    rollout, or the eager model for a compiled variant), both from :meth:`Step.first_costs`.

    With random weights the candidates' costs are nearly equal, so rounding can swap two of them at the
    top-k boundary and the two searches then part (``plans_match`` false) although both rollouts agree:
    ``topk_gap`` (the k-th and (k+1)-th best costs' difference) below ``max_abs_diff`` says that is why.
    """
    top = torch.sort(ref).values
    return {
        "max_abs_diff": float((fast - ref).abs().max()),
        "cost_spread": float(ref.max() - ref.min()),
        "topk_gap": float(top[k] - top[k - 1]) if k < len(top) else None,
        "topk_match": set(torch.topk(-fast, k).indices.tolist()) == set(torch.topk(-ref, k).indices.tolist()),
    }


def agreement_line(c: dict) -> str:
    """One line of :func:`cost_agreement`'s result."""
    gap = "none" if c["topk_gap"] is None else f"{c['topk_gap']:.1e}"
    return (
        f"differ by at most {c['max_abs_diff']:.1e} (spread {c['cost_spread']:.1e}, top-k gap {gap}, "
        f"same top-k: {c['topk_match']})"
    )


def bench_horizon(model, eager, z, s, goal, args, H: int) -> dict:
    """Everything measured for one horizon (see the module docstring); ``model`` plans, ``eager`` (the same
    model without torch.compile) records the products and runs the naive reference."""
    step = Step(args, H, z, s, goal)
    plan = functools.partial(step, model)

    t0 = time.perf_counter()
    result = plan()  # warm-up (allocator; compilation with --compile)
    first_call = time.perf_counter() - t0
    with MatmulRecorder() as rec:
        step(eager)
    ref = MatmulReference(rec.counts, inner=args.inner)
    ref_times, step_times = [ref.measure()], []
    for _ in range(args.repeats):  # interleaved: every step has a reference run before and after it
        t0 = time.perf_counter()
        result = plan()
        step_times.append(time.perf_counter() - t0)
        ref_times.append(ref.measure())
    t_step, t_ref = min(step_times), min(ref_times)
    out = {
        "horizon": H,
        "seconds_per_step": t_step,
        "seconds_per_step_spread": spread(step_times),
        "first_call_seconds": first_call,
        "rollouts": result.info["rollouts"],
        "executed_matmul_flops": ref.flops,
        "model_flops_per_step": result.info["rollouts"] * model.flops_per_rollout(H),
        "achieved_matmul_flops_per_s": ref.flops / t_step,
        "matmul_flops_per_s": ref.flops / t_ref,
        "matmul_flops_per_s_spread": spread([ref.flops / t for t in ref_times]),
        "fraction_of_matmul_rate": t_ref / t_step,
        "fraction_of_matmul_rate_median": statistics.median(ref_times) / statistics.median(step_times),
        "matmul_shapes": ref.shapes(),
    }
    if not args.no_naive:
        naive = NaiveRollout(eager)
        naive_times = []
        for _ in range(args.naive_repeats):
            t0 = time.perf_counter()
            r_naive = step(naive)
            naive_times.append(time.perf_counter() - t0)
        out["seconds_per_step_naive"] = min(naive_times)
        out["speedup_vs_naive"] = min(naive_times) / t_step
        out["plans_match"] = bool(torch.allclose(result.actions, r_naive.actions, atol=1e-4))
        out["costs_vs_naive"] = cost_agreement(step.first_costs(model), step.first_costs(naive), step.cfg.topk)
    if not args.no_profile:
        out["profile"] = profile_step(plan, None if args.compile else model)
    return out


def start_and_goal(model, cache_dir: str | None) -> tuple[dict, dict]:
    """The step's start and goal latents ``{view: [P, D]}`` in model space: the first and last cached frame of
    ``cache_dir``'s first episode, or random ones. With random weights or random latents the candidates' costs
    nearly tie (see :func:`cost_agreement`); a trained model on real frames separates them."""
    if cache_dir is None:
        return tuple({v: torch.randn(model.num_patches, model.enc_dim) for v in model.views} for _ in range(2))
    from duetwm.train.cache import FeatureCache

    cache = FeatureCache(cache_dir)
    rows = cache.rows[cache.ep_offsets[0] : cache.ep_offsets[1]]
    feats = cache.features(str(cache.episode_ids[0]), [int(rows[0]), int(rows[-1])], views=model.views)
    lat = model.latents({v: f.float() for v, f in feats.items()})  # {v: [2, P, D]}
    return {v: x[0] for v, x in lat.items()}, {v: x[1] for v, x in lat.items()}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="cpu-duet", help="model preset (random weights)")
    ap.add_argument("--checkpoint", default=None, help="a trained run or checkpoint directory instead of --config")
    ap.add_argument(
        "--cache",
        default=None,
        help="with --checkpoint: a feature cache (duet encode) whose first episode gives the start (first frame) "
        "and the goal (last frame); default: random latents",
    )
    ap.add_argument("--samples", type=int, default=128)
    ap.add_argument("--horizons", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--iterations", type=int, default=2)
    ap.add_argument("--chunk-size", type=int, default=None, help="samples per rollout call (default: the config's)")
    ap.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32")
    ap.add_argument("--repeats", type=int, default=10, help="timed planning steps (references: one more)")
    ap.add_argument("--inner", type=int, default=3, help="calls per product in one reference pass (best kept)")
    ap.add_argument("--naive-repeats", type=int, default=2)
    ap.add_argument("--no-naive", action="store_true", help="skip the naive rollout (no plans_match)")
    ap.add_argument("--no-profile", action="store_true", help="skip the torch.profiler breakdown")
    ap.add_argument("--compile", action="store_true", help="plan with torch.compile on the heads and cross-view blocks")
    ap.add_argument("--freeze", action="store_true", help="with --compile: inductor freezing (weights as constants)")
    ap.add_argument("--static", action="store_true", help="with --compile: one graph per input shape (dynamic=False)")
    ap.add_argument(
        "--compare",
        default=None,
        help=f"comma-separated variants timed interleaved in this one process ({', '.join(VARIANTS)}); "
        "replaces --compile / --static / --freeze; no naive rollout, no profile",
    )
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: leave the default)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.inner < 1 or args.naive_repeats < 1:
        ap.error("--repeats, --inner and --naive-repeats must be >= 1")
    if (args.freeze or args.static) and not args.compile:
        ap.error("--freeze and --static need --compile")
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.cache and not args.checkpoint:
        ap.error("--cache needs --checkpoint")
    torch.manual_seed(0)
    if args.checkpoint:
        from duetwm.train.checkpoint import load_world_model

        model, cfg = load_world_model(args.checkpoint, with_encoder=False)
        args.config = str(args.checkpoint)
    else:
        cfg = load_config(args.config)
        # EfficientNet-Lite0 block 10 at 128 px: 8x8 patches of 112 channels (the CPU presets' encoder).
        grid = (cfg.encoder.image_size // 16, cfg.encoder.image_size // 16)
        dim = 112 if cfg.encoder.name == "efficientnet-lite0" else 1280
        model = build_world_model(cfg.model, enc_dim=dim, patch_grid=grid).eval()
    if args.chunk_size is None:
        args.chunk_size = cfg.plan.chunk_size
    eager = model
    if args.compile:  # (compile_rollout is absent from older trees measured as "before")
        model = build_variant(eager, "compile" + "-static" * args.static + "-freeze" * args.freeze)
    z, goal = start_and_goal(eager, args.cache)
    s = torch.tensor([0.5, 0.0, 0.3, 3.1, 0.0, 0.0, 0.0])
    if args.compare:
        return run_compare(args, eager, z, s, goal)
    out = run_header(args) | {"compile": args.compile, "freeze": args.freeze, "static": args.static, "horizons": {}}
    with torch.no_grad():
        for H in args.horizons:
            out["horizons"][str(H)] = bench_horizon(model, eager, z, s, goal, args, H)
    out["fraction_of_matmul_rate"] = {h: r["fraction_of_matmul_rate"] for h, r in out["horizons"].items()}
    out["profile_top_ops"] = {h: r["profile"]["top_ops"] for h, r in out["horizons"].items() if "profile" in r}
    out["paper_step_flops_h1"] = paper_step_flops(1)
    out["paper_step_flops_h2"] = paper_step_flops(2)
    if args.json:
        print(json.dumps(out))
        return out
    print(
        f"planning step ({args.config}, N={args.samples}, I={args.iterations}, chunk {args.chunk_size}, "
        f"{args.dtype}{', compiled' if args.compile else ''}, {out['threads']} threads, CPU {out['cpu']})"
    )
    for H, r in out["horizons"].items():
        st, mm = r["seconds_per_step_spread"], r["matmul_flops_per_s_spread"]
        print(
            f"H={H}: {r['seconds_per_step']:.3f} s per step (median {st['median']:.3f}, max {st['max']:.3f}, "
            f"n={st['n']}; first call {r['first_call_seconds']:.2f} s)"
        )
        print(
            f"  {r['executed_matmul_flops'] / 1e9:.2f} GFLOP of matrix products: "
            f"{r['achieved_matmul_flops_per_s'] / 1e9:.1f} GFLOP/s vs {r['matmul_flops_per_s'] / 1e9:.1f} GFLOP/s "
            f"for the same products alone (spread {mm['min'] / 1e9:.1f}-{mm['max'] / 1e9:.1f}): "
            f"{100 * r['fraction_of_matmul_rate']:.0f}% of the matmul rate "
            f"(median/median {100 * r['fraction_of_matmul_rate_median']:.0f}%)"
        )
        if "plans_match" in r:
            print(
                f"  naive rollout {r['seconds_per_step_naive']:.3f} s: speed-up {r['speedup_vs_naive']:.2f}x, "
                f"plans match: {r['plans_match']}; one batch's costs {agreement_line(r['costs_vs_naive'])}"
            )
        if "profile" in r:
            parts = ", ".join(f"{k} {100 * v['share']:.0f}%" for k, v in r["profile"]["parts"].items())
            print(f"  profile: {parts}")
            top = ", ".join(f"{o['op']} {100 * o['share']:.0f}%" for o in r["profile"]["top_ops"])
            print(f"  top ops: {top}")
    print(f"square 1024 fp32 matmul: {out['square_1024_matmul_flops_per_s'] / 1e9:.1f} GFLOP/s (context only)")
    print(
        f"paper configuration (DUET-DINO, N=800, I=2): {out['paper_step_flops_h1'] / 1e12:.0f} TFLOP per step "
        f"at H=1, {out['paper_step_flops_h2'] / 1e12:.0f} TFLOP at H=2"
    )
    return out


def run_header(args) -> dict:
    """What every JSON result starts with: the step's settings and the machine."""
    return {
        "config": args.config,
        "cache": args.cache,
        "samples": args.samples,
        "iterations": args.iterations,
        "chunk_size": args.chunk_size,
        "dtype": args.dtype,
        "threads": torch.get_num_threads(),
        "cpu": cpu_support(),
        "square_1024_matmul_flops_per_s": square_matmul_rate(),
    }


def run_compare(args, eager, z, s, goal) -> dict:
    """``--compare``: the variants against one interleaved reference, per horizon."""
    if args.compile or args.static or args.freeze:
        raise SystemExit("--compare names its variants itself; leave out --compile, --static and --freeze")
    names = [n.strip() for n in args.compare.split(",") if n.strip()]
    models = {n: build_variant(eager, n) for n in names}
    out = run_header(args) | {"compare": names, "horizons": {}}
    with torch.no_grad():
        for H in args.horizons:
            out["horizons"][str(H)] = compare_horizon(models, eager, z, s, goal, args, H)
    if args.json:
        print(json.dumps(out))
        return out
    print(
        f"planning step ({args.config}, N={args.samples}, I={args.iterations}, chunk {args.chunk_size}, "
        f"{args.dtype}, {out['threads']} threads), variants interleaved with one reference"
    )
    for H, r in out["horizons"].items():
        mm = r["matmul_flops_per_s_spread"]
        print(f"H={H}: reference {mm['max'] / 1e9:.0f} GFLOP/s best, {mm['median'] / 1e9:.0f} median")
        for name, v in r["variants"].items():
            st = v["seconds_per_step_spread"]
            print(
                f"  {name:22s} {st['min']:.3f} s (median {st['median']:.3f}), first call {v['first_call_seconds']:.1f} s: "
                f"{100 * v['fraction_of_matmul_rate']:.0f}% of the matmul rate "
                f"(median/median {100 * v['fraction_of_matmul_rate_median']:.0f}%), same plan as eager: {v['plan_equals_eager']}"
            )
            if v["costs_vs_eager"] is not None:
                print(f"  {'':22s} one batch's costs against eager's: {agreement_line(v['costs_vs_eager'])}")
    return out


if __name__ == "__main__":
    main()
