"""Planner search sweep: success rate against planning compute, on a trained world model.

Every *point* of the sweep is one planner setting (optimizer, N samples, I iterations, warm start on/off,
CEM elite fraction) over a base plan config (the checkpoint's own, or a ``--plan`` preset). Each point
becomes one entry of :func:`duetwm.eval.runner.evaluate` on every suite, so it runs with the study's
shared per-run seeds, writes per-run JSON under ``OUT/<suite>/runs/<point>/`` and resumes: finished runs
(hence finished points) are skipped. The sweep then writes

- ``OUT/search.json``: per suite and point, the success rate with its 95% Wilson interval, the rollouts per
  planning step (``N * I`` samples + the zero-action baseline + the final plan, as the planner counts them),
  the median measured seconds per planning step, and the cheapest point whose SR lies at or above the
  lower end of the reference point's interval (the paper's search, N=800, I=2, top-50, by default);
- ``OUT/search.md``: the same as tables, cheapest first;
- ``OUT/search.png``: SR with 95% intervals against rollouts per planning step (log axis), one panel per suite.

    python benchmarks/plan_search.py --checkpoint runs/study/train/duet --out runs/plan_search \\
        --samples 16 32 64 128 256 800 --iterations 1 2 3 --warm-start off on --optimizers cem mppi \\
        --elite-fractions 0.0625 0.125 --runs 2 --workers 2
"""

from __future__ import annotations

import argparse
import itertools
import json
import re
import statistics
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from duetwm.config import load_config, plan_preset, plan_presets
from duetwm.core import atomic_path, write_json, write_text
from duetwm.errors import ConfigError
from duetwm.eval.runner import Entry, evaluate, load_records, run_path, suite_tasks, write_results
from duetwm.eval.stats import paired_comparison
from duetwm.plan.config import PlanConfig

SUITES = ("reach", "angled_reach")


@dataclass(frozen=True)
class SearchPoint:
    """One planner setting of the sweep.

    Attributes:
        optimizer: ``cem`` or ``mppi``.
        samples: N action sequences per iteration.
        iterations: I optimiser iterations per planning step.
        warm_start: start each step from the previous plan shifted by the executed actions.
        elite_fraction: CEM's top-k as a fraction of N (``topk = max(1, round(fraction * N))``); ``None``
            for MPPI, which weights every sample.
    """

    optimizer: str
    samples: int
    iterations: int
    warm_start: bool
    elite_fraction: float | None = None

    def __post_init__(self):
        if self.optimizer not in ("cem", "mppi"):
            raise ConfigError(f"search point optimizer {self.optimizer!r}: must be 'cem' or 'mppi'")
        if self.samples < 1 or self.iterations < 1:
            raise ConfigError(f"search point N={self.samples}, I={self.iterations}: both must be >= 1")
        if self.optimizer == "cem" and not (self.elite_fraction is not None and 0 < self.elite_fraction <= 1):
            raise ConfigError(f"search point elite_fraction={self.elite_fraction!r}: CEM needs a value in (0, 1]")

    @classmethod
    def parse(cls, name: str) -> SearchPoint:
        """The point a :attr:`name` stands for (``cem-N64-I2-k8-warm``, ``mppi-N32-I1-cold``)."""
        m = re.fullmatch(r"(cem|mppi)-N(\d+)-I(\d+)(?:-k(\d+))?-(warm|cold)", name)
        if m is None or (m[1] == "cem") != (m[4] is not None):
            raise ConfigError(
                f"search point {name!r}: expected cem-N<samples>-I<iterations>-k<topk>-warm|cold "
                "or mppi-N<samples>-I<iterations>-warm|cold"
            )
        n = int(m[2])
        return cls(m[1], n, int(m[3]), m[5] == "warm", None if m[4] is None else int(m[4]) / max(n, 1))

    @property
    def topk(self) -> int | None:
        if self.elite_fraction is None:
            return None
        return max(1, min(self.samples, round(self.elite_fraction * self.samples)))

    @property
    def name(self) -> str:
        """Entry name (file-system safe): ``cem-N800-I2-k50-cold``, ``mppi-N64-I1-warm``."""
        k = f"-k{self.topk}" if self.topk is not None else ""
        return f"{self.optimizer}-N{self.samples}-I{self.iterations}{k}-{'warm' if self.warm_start else 'cold'}"

    @property
    def rollouts(self) -> int:
        """Rollouts per planning step: the samples of every iteration, the zero-action baseline, the final plan."""
        return self.samples * self.iterations + 2

    def plan(self, base: PlanConfig) -> PlanConfig:
        """``base`` with this point's settings."""
        topk = self.topk if self.topk is not None else min(base.topk, self.samples)
        return replace(
            base,
            optimizer=self.optimizer,
            samples=self.samples,
            iterations=self.iterations,
            warm_start=self.warm_start,
            topk=topk,
        )


# The paper's simulation search (N=800, top-k 50, 2 iterations); its warm start is not stated (ours: off).
PAPER_POINT = SearchPoint("cem", 800, 2, False, 50 / 800)


def grid(
    samples=(16, 32, 64, 128, 256, 800),
    iterations=(1, 2, 3),
    warm_starts=(False, True),
    optimizers=("cem", "mppi"),
    elite_fractions=(50 / 800, 0.125),
) -> list[SearchPoint]:
    """Every combination (MPPI has no elite fraction, so one MPPI point per N, I, warm start), cheapest first."""
    points = []
    for opt, n, i, ws in itertools.product(optimizers, samples, iterations, warm_starts):
        fracs = elite_fractions if opt == "cem" else (None,)
        points += [SearchPoint(opt, int(n), int(i), bool(ws), None if f is None else float(f)) for f in fracs]
    unique = {p.name: p for p in points}  # fractions that round to the same top-k are one setting
    return sorted(unique.values(), key=lambda p: (p.rollouts, p.name))


def _plan_seconds(out: Path, entry: str, tasks: list[str], runs: int) -> float | None:
    """Median planning time per step over the finished runs of one entry (from the per-run logs)."""
    secs = []
    for task in tasks:
        for r in range(runs):
            p = run_path(out, entry, task, r)
            if p.is_file():
                secs += [s["plan_seconds"] for s in json.loads(p.read_text()).get("log", []) if "plan_seconds" in s]
    return statistics.median(secs) if secs else None


def summarize(
    results: dict, points: list[SearchPoint], reference: SearchPoint, seconds: dict, paired: dict | None = None
) -> dict:
    """One suite's rows (cheapest first) and the cheapest point within the reference point's interval.

    ``paired``: ``{point: duetwm.eval.stats.paired_comparison(point, reference)}`` over the runs both have
    (the same case, run and seed), reported with each row."""
    rows = []
    paired = paired or {}
    for p in points:
        overall = results["entries"][p.name]["overall"]
        vs = paired.get(p.name)
        rows.append(
            {
                "point": p.name,
                **asdict(p),
                "topk": p.topk,
                "rollouts_per_step": p.rollouts,
                "runs": overall["runs"],
                "sr": overall["sr"],
                "sr_lo": overall["sr_lo"],
                "sr_hi": overall["sr_hi"],
                "plan_seconds_median": seconds.get(p.name),
                "vs_reference": None
                if vs is None
                else {k: vs[k] for k in ("pairs", "only_a", "only_b", "mcnemar_p", "fpe_wins", "fpe_losses")},
            }
        )
    rows.sort(key=lambda r: (r["rollouts_per_step"], r["point"]))
    ref = next((r for r in rows if r["point"] == reference.name), None)
    cheapest = None
    if ref is not None and ref["runs"]:
        within = [r for r in rows if r["runs"] and r["sr"] >= ref["sr_lo"]]
        if within:
            best = within[0]
            cheapest = {
                "point": best["point"],
                "rollouts_per_step": best["rollouts_per_step"],
                "fewer_rollouts_than_reference": ref["rollouts_per_step"] / best["rollouts_per_step"],
            }
    return {
        "reference": reference.name,
        "rows": rows,
        "cheapest_within_reference_interval": cheapest,
        "complete": results.get("complete", False),
    }


def markdown(summary: dict, checkpoint: str) -> str:
    """``search.md``: one table per suite, cheapest setting first."""
    lines = [f"# Planner search: SR against rollouts per planning step ({checkpoint})", ""]
    for suite, s in summary["suites"].items():
        lines += [f"## {suite}" + ("" if s["complete"] else " (incomplete)"), ""]
        lines += [
            "| setting | optimizer | N | I | warm start | top-k | rollouts / step | runs | SR % (95% CI) | s / step "
            "| vs reference: only this / only ref (McNemar p), FPE W / L |",
            "| --- | --- | ---: | ---: | --- | ---: | ---: | ---: | --- | ---: | --- |",
        ]
        for r in s["rows"]:
            sr = f"{r['sr']:.0f} ({r['sr_lo']:.0f}-{r['sr_hi']:.0f})" if r["runs"] else "--"
            vs = r.get("vs_reference")
            paired = (
                f"{vs['only_a']} / {vs['only_b']} (p = {vs['mcnemar_p']:.3f}), {vs['fpe_wins']} / {vs['fpe_losses']} "
                f"of {vs['pairs']}"
                if vs and vs["pairs"] and r["point"] != s["reference"]
                else "--"
            )
            secs = f"{r['plan_seconds_median']:.2f}" if r["plan_seconds_median"] is not None else "--"
            mark = " (reference)" if r["point"] == s["reference"] else ""
            lines.append(
                f"| {r['point']}{mark} | {r['optimizer']} | {r['samples']} | {r['iterations']} | "
                f"{'on' if r['warm_start'] else 'off'} | {r['topk'] if r['topk'] is not None else '--'} | "
                f"{r['rollouts_per_step']} | {r['runs']} | {sr} | {secs} | {paired} |"
            )
        c = s["cheapest_within_reference_interval"]
        lines.append("")
        if c is None:
            lines.append(
                f"Cheapest setting within the interval of {s['reference']}: not known yet (reference not run)."
            )
        else:
            lines.append(
                f"Cheapest setting with SR at or above the lower end of {s['reference']}'s interval: **{c['point']}**, "
                f"{c['rollouts_per_step']} rollouts per step ({c['fewer_rollouts_than_reference']:.1f}x fewer)."
            )
        lines.append("")
    lines.append("s / step: median measured planning time per step during the sweep (workers share the machine).")
    return "\n".join(lines) + "\n"


def plot(summary: dict, path: Path) -> None:
    """``search.png``: SR with 95% Wilson intervals against rollouts per planning step, one panel per suite."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suites = summary["suites"]
    fig, axes = plt.subplots(1, len(suites), figsize=(6 * len(suites), 4.5), squeeze=False)
    styles = {("cem", False): ("o", "C0"), ("cem", True): ("s", "C1"), ("mppi", False): ("^", "C2")}
    styles[("mppi", True)] = ("v", "C3")
    for ax, (suite, s) in zip(axes[0], suites.items()):
        for i, ((opt, ws), (marker, color)) in enumerate(styles.items()):
            rows = [r for r in s["rows"] if r["runs"] and r["optimizer"] == opt and r["warm_start"] == ws]
            if not rows:
                continue
            shift = 1 + 0.04 * (i - 1.5)  # side by side where several settings cost the same (log axis)
            x = [r["rollouts_per_step"] * shift for r in rows]
            y = [r["sr"] for r in rows]
            err = [[r["sr"] - r["sr_lo"] for r in rows], [r["sr_hi"] - r["sr"] for r in rows]]
            label = f"{opt.upper()}, warm start {'on' if ws else 'off'}"
            ax.errorbar(x, y, yerr=err, fmt=marker, color=color, capsize=3, alpha=0.8, label=label)
        ref = next((r for r in s["rows"] if r["point"] == s["reference"] and r["runs"]), None)
        if ref is not None:
            ax.axhspan(ref["sr_lo"], ref["sr_hi"], color="grey", alpha=0.15, label=f"{s['reference']} 95% CI")
        ax.set_xscale("log")
        ax.set_xlabel("rollouts per planning step")
        ax.set_ylabel("SR (%)")
        ax.set_ylim(-2, 102)
        ax.set_title(suite)
        ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def run_search(
    checkpoint: str,
    out: str | Path,
    suites: dict[str, list[str]],
    points: list[SearchPoint],
    runs: int | dict[str, int],
    base_plan: PlanConfig,
    views: list[str],
    image_size: int | None,
    seed: int = 0,
    workers: int = 1,
    max_steps: int | None = None,
    reference: SearchPoint = PAPER_POINT,
    reference_runs: int | None = None,
    progress: bool = True,
    device: str = "cpu",
    task_indices: dict[str, list[int]] | None = None,
) -> dict:
    """Evaluate every point on every suite (resumable), then write ``search.json``, ``search.md``, ``search.png``.

    Args:
        checkpoint: the world model's run directory (planner ``cem`` entries, as ``duet eval --checkpoint``).
        out: results directory; suite ``S`` goes to ``out/S`` (a ``duet eval`` results directory).
        suites: ``{suite: case names}`` (``duetwm.eval.runner.suite_tasks`` gives a suite's cases).
        task_indices: ``{suite: each case's index for its seeds}`` where ``suites`` holds a subset (default:
            the cases' positions), as ``duetwm.eval.runner.build_jobs`` takes them.
        points: the settings to run (:func:`grid`).
        runs: runs per case, for every suite or ``{suite: runs}``.
        base_plan: the plan config the points modify (horizon, temperature, std, bounds come from it).
        views, image_size: the model's views and render size (for the entries).
        reference: the point the cheapest setting is compared with (the paper's search by default).
        reference_runs: runs per case of the reference point where it is too slow for ``runs`` (at most
            ``runs``; its runs are the first ones of every other point, so the paired comparison uses them).
    """
    out = Path(out)
    names = [p.name for p in points]
    if len(set(names)) != len(names):
        raise ConfigError(f"search points must differ: {names}")
    per_suite = runs if isinstance(runs, dict) else {suite: runs for suite in suites}
    if min(per_suite.values()) < 1 or (reference_runs is not None and reference_runs < 1):
        raise ConfigError(f"runs {runs!r} / reference_runs {reference_runs!r}: must be >= 1")
    summary = {
        "checkpoint": str(checkpoint),
        "runs_per_case": per_suite,
        "reference_runs_per_case": reference_runs,
        "seed": seed,
        "suites": {},
    }
    for suite, tasks in suites.items():
        n = per_suite[suite]
        counts = {p.name: min(n, reference_runs or n) if p.name == reference.name else n for p in points}
        entries = [
            Entry(
                p.name, "cem", checkpoints=[str(checkpoint)], plan=p.plan(base_plan), views=views, image_size=image_size
            )
            for p in points
        ]
        for count in sorted(set(counts.values()), reverse=True):
            evaluate(
                [e for e in entries if counts[e.name] == count],
                tasks,
                count,
                seed,
                out / suite,
                workers=workers,
                title=f"planner search, {suite}",
                progress=progress,
                max_steps=max_steps,
                device=device,
                task_indices=(task_indices or {}).get(suite),
            )
        results = write_results(out / suite, entries, tasks, counts, title=f"planner search, {suite}")
        seconds = {p.name: _plan_seconds(out / suite, p.name, tasks, counts[p.name]) for p in points}
        paired = {}
        if reference.name in counts:
            keyed = {
                name: {(r["task"], r["run"]): r for r in load_records(out / suite, name, tasks, c)}
                for name, c in counts.items()
            }
            paired = {name: paired_comparison(keyed[name], keyed[reference.name]) for name in counts}
        summary["suites"][suite] = summarize(results, points, reference, seconds, paired)
    write_json(out / "search.json", summary, indent=1)
    write_text(out / "search.md", markdown(summary, str(checkpoint)))
    plot(summary, out / "search.png")
    return summary


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description="Planner search sweep: SR with 95%% intervals vs rollouts per step.")
    ap.add_argument("--checkpoint", required=True, help="run directory of the trained world model")
    ap.add_argument("--out", required=True, help="results directory (resumable)")
    ap.add_argument("--suites", nargs="+", default=list(SUITES), choices=SUITES)
    ap.add_argument("--tasks", default=None, help="comma-separated subset of each suite's cases")
    ap.add_argument(
        "--runs", type=int, nargs="+", default=[1], help="runs per case (the paper: 10), one value or one per --suites"
    )
    ap.add_argument(
        "--reference-runs", type=int, default=None, help="fewer runs per case for the reference point (the slowest)"
    )
    ap.add_argument(
        "--point",
        action="append",
        default=[],
        metavar="NAME",
        help="run these points (cem-N64-I2-k8-cold, mppi-N32-I1-warm) instead of the grid; repeatable",
    )
    ap.add_argument("--samples", type=int, nargs="+", default=[16, 32, 64, 128, 256, 800])
    ap.add_argument("--iterations", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--warm-start", nargs="+", choices=("off", "on"), default=["off", "on"])
    ap.add_argument("--optimizers", nargs="+", choices=("cem", "mppi"), default=["cem", "mppi"])
    ap.add_argument("--elite-fractions", type=float, nargs="+", default=[50 / 800, 0.125], help="CEM top-k / N")
    ap.add_argument("--no-reference", action="store_true", help="do not add the paper's point (N=800, I=2, top-50)")
    ap.add_argument("--plan", default=None, help="base planner preset or YAML (default: the checkpoint's plan)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--max-steps", type=int, default=None, help="override the tasks' step budget")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--list", action="store_true", help="print the points and their rollouts, run nothing")
    args = ap.parse_args(argv)
    if min(args.runs) < 1 or args.workers < 1:
        raise ConfigError(f"--runs {args.runs} and --workers {args.workers}: both must be >= 1")
    if len(args.runs) not in (1, len(args.suites)):
        raise ConfigError(f"--runs {args.runs}: give one value or one per suite ({args.suites})")
    runs = dict(zip(args.suites, args.runs * len(args.suites) if len(args.runs) == 1 else args.runs, strict=True))
    if args.point:
        points = sorted({SearchPoint.parse(n) for n in args.point}, key=lambda p: (p.rollouts, p.name))
    else:
        points = grid(
            args.samples, args.iterations, [w == "on" for w in args.warm_start], args.optimizers, args.elite_fractions
        )
    if not args.no_reference and PAPER_POINT.name not in {p.name for p in points}:
        points = sorted([*points, PAPER_POINT], key=lambda p: (p.rollouts, p.name))
    if args.list:
        for p in points:
            print(f"{p.name}: {p.rollouts} rollouts per planning step")
        return {"points": [p.name for p in points]}
    from duetwm.train.checkpoint import load_world_model  # torch and the model code: not needed for --list

    cfg = load_world_model(args.checkpoint, device="cpu", with_encoder=False)[1]
    if args.plan is None:
        base = cfg.plan
    elif args.plan in plan_presets():
        base = plan_preset(args.plan)
    else:
        base = load_config(args.plan).plan
    suites, indices = {}, {}
    for s in args.suites:
        everything = tasks = suite_tasks(s)
        if args.tasks:
            wanted = [t.strip() for t in args.tasks.split(",") if t.strip()]
            tasks = [t for t in tasks if t in wanted]
            if not tasks:
                raise ConfigError(f"--tasks {args.tasks!r}: none of them is in suite {s!r}")
        suites[s], indices[s] = tasks, [everything.index(t) for t in tasks]  # a subset keeps the suite's seeds
    summary = run_search(
        args.checkpoint,
        args.out,
        suites,
        points,
        runs,
        base,
        list(cfg.model.views),
        cfg.encoder.image_size,
        seed=args.seed,
        workers=args.workers,
        max_steps=args.max_steps,
        reference_runs=args.reference_runs,
        device=args.device,
        task_indices=indices,
    )
    print(Path(args.out, "search.md").read_text())
    return summary


if __name__ == "__main__":
    main()
