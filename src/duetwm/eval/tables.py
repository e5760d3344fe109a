"""Aggregate per-run results into the paper's metrics, Markdown tables and a plot.

Metrics per entry (a model or a baseline), over all its runs and per task:

- SR: success rate in percent;
- FPE: final position error in cm (at the last step, whether or not the run succeeded), mean +- std;
- FAE: final angular error in degrees (``2 acos |q_e . q_g|``), mean +- std;
- stage-wise SR for multi-stage tasks (lift: reach, grasp, lift), from each run's ``stages`` record.

The aggregate table is laid out like the paper's: ``| Side | Wrist | Predictor | SR | FPE | FAE |``
with check marks for the views the entry uses (baselines use none). The per-run records lie at
:func:`run_path` (``OUT/runs/<entry>/<case>/runNNNN.json``, videos beside them).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from duetwm.core import atomic_path

CHECK, DASH = "✓", "--"


def case_dir(task: str) -> str:
    """File-system name of a suite case (``reach_milk/bg=wood/layout=L2`` -> ``reach_milk__bg=wood__layout=L2``)."""
    return str(task).replace("/", "__")


def run_path(out: Path, entry: str, task: str, run: int) -> Path:
    """The record of run ``run`` of ``entry`` on ``task`` under the results folder ``out``."""
    return Path(out) / "runs" / entry / case_dir(task) / f"run{run:04d}.json"


def held_at_end(record: dict) -> bool | None:
    """Whether a run ends within its task's tolerances. SR latches at the first arrival and the run goes
    on to its budget, so a run can succeed and end far from the goal. ``None`` where the final errors
    cannot tell: a multi-stage task (its last stage also needs the object held) or a task this package
    does not define. An unstable run is not held."""
    from duetwm.sim.metrics import within
    from duetwm.sim.tasks import TASKS, EvalCase

    task = TASKS.get(EvalCase.from_name(record["task"]).task) if "task" in record else None
    if task is None or len(task.stages) != 1:
        return None
    if record.get("unstable_step") is not None:
        return False
    stage = task.stages[0]
    ori = math.radians(float(record["final_orientation_error"]))  # records keep degrees, tolerances radians
    return within(float(record["final_position_error"]), ori, stage.pos_tol, stage.ori_tol)


def summarize(records: list[dict]) -> dict:
    """Metrics of a list of per-run records (``success``, ``final_position_error`` m, ``final_orientation_error`` deg).

    ``sr_lo``/``sr_hi`` are the 95% Wilson interval of SR. A run the simulator reported unstable
    (``unstable_step`` set) counts as a failure in SR, is left out of FPE and FAE (its final pose is
    the physics' blow-up, not the planner's), and is counted in ``unstable``. ``held``: the percentage of
    runs that end within their task's tolerances (:func:`held_at_end`; NaN unless every run can tell).
    """
    from duetwm.eval.stats import wilson_interval

    n = len(records)
    if n == 0:
        return {
            "runs": 0,
            "sr": math.nan,
            "sr_lo": math.nan,
            "sr_hi": math.nan,
            "fpe_mean": math.nan,
            "fpe_std": math.nan,
            "fae_mean": math.nan,
            "fae_std": math.nan,
            "stage_sr": {},
            "unstable": 0,
            "held": math.nan,
        }
    succ = np.array([bool(r["success"]) for r in records], dtype=np.float64)
    stable = [r for r in records if r.get("unstable_step") is None]
    fpe = np.array([r["final_position_error"] for r in stable], dtype=np.float64) * 100.0  # cm
    fae = np.array([r["final_orientation_error"] for r in stable], dtype=np.float64)
    stages: dict[str, list[float]] = {}
    for r in records:
        for name, ok in (r.get("stages") or {}).items():
            stages.setdefault(name, []).append(float(bool(ok) and r.get("unstable_step") is None))
    lo, hi = wilson_interval(int(succ.sum()), n)
    nan = math.nan
    held = [h for h in map(held_at_end, records) if h is not None]
    return {
        "runs": n,
        "sr": 100.0 * float(succ.mean()),
        "sr_lo": lo,
        "sr_hi": hi,
        "fpe_mean": float(fpe.mean()) if len(fpe) else nan,
        "fpe_std": float(fpe.std()) if len(fpe) else nan,
        "fae_mean": float(fae.mean()) if len(fae) else nan,
        "fae_std": float(fae.std()) if len(fae) else nan,
        "stage_sr": {k: 100.0 * float(np.mean(v)) for k, v in stages.items()},
        "unstable": n - len(stable),
        "held": 100.0 * float(np.mean(held)) if len(held) == n else nan,
    }


def aggregate(records_by_entry: dict[str, list[dict]], entries_meta: dict[str, dict] | None = None) -> dict:
    """``{entry: [records]}`` -> ``{"entries": {entry: {"views", "overall", "tasks": {task: metrics}}}}``."""
    entries_meta = entries_meta or {}
    out = {}
    for entry, recs in records_by_entry.items():
        tasks: dict[str, list[dict]] = {}
        for r in recs:
            tasks.setdefault(r["task"], []).append(r)
        out[entry] = {
            "views": list(entries_meta.get(entry, {}).get("views", [])),
            "kind": entries_meta.get(entry, {}).get("kind", ""),
            "overall": summarize(recs),
            "tasks": {t: summarize(rs) for t, rs in sorted(tasks.items())},
            "unstable_runs": [
                f"{r['task']} run {r.get('run')} (step {r['unstable_step']})"
                for r in recs
                if r.get("unstable_step") is not None
            ],
        }
    return {"entries": out}


def mean_std(mean: float, std: float) -> str:
    """A metric's mean ± std for a table cell, e.g. ``6.3 ± 6.3`` (``n/a`` when there is none)."""
    return "n/a" if math.isnan(mean) else f"{mean:.1f} ± {std:.1f}"


def _sr(v: float) -> str:
    return "n/a" if math.isnan(v) else f"{v:.1f}%"


def sr_interval(m: dict) -> str:
    """SR with its 95% Wilson interval, e.g. ``70.0% [39.7, 89.2]``."""
    if math.isnan(m["sr"]):
        return "n/a"
    return f"{m['sr']:.1f}% [{m.get('sr_lo', math.nan):.0f}, {m.get('sr_hi', math.nan):.0f}]"


def markdown_tables(results: dict, title: str = "") -> str:
    """The aggregate table (paper layout) followed by one per-task breakdown table per entry."""
    entries = results["entries"]
    stage_names = list(dict.fromkeys(s for e in entries.values() for s in e["overall"]["stage_sr"]))  # task order
    lines = []
    if title:
        lines += [f"## {title}", ""]
    with_held = any(not math.isnan(e["overall"].get("held", math.nan)) for e in entries.values())
    head = ["Side", "Wrist", "Predictor", "Runs", "SR (%) [95% CI] ↑"] + ["Held (%) ↑"] * with_held
    head += ["FPE (cm) ↓", "FAE (°) ↓", "Unstable"] + [f"{s} SR (%) ↑" for s in stage_names]
    lines += ["| " + " | ".join(head) + " |", "|" + "|".join([":-:", ":-:", ":--"] + [":-:"] * (len(head) - 3)) + "|"]
    unstable_runs = []
    for name, e in entries.items():
        m = e["overall"]
        views = e.get("views", [])
        row = [
            CHECK if "side" in views else DASH,
            CHECK if "wrist" in views else DASH,
            name,
            str(m["runs"]),
            sr_interval(m),
            *([_sr(m.get("held", math.nan))] * with_held),
            mean_std(m["fpe_mean"], m["fpe_std"]),
            mean_std(m["fae_mean"], m["fae_std"]),
            str(m.get("unstable", 0)),
        ]
        row += [_sr(m["stage_sr"].get(s, math.nan)) for s in stage_names]
        lines.append("| " + " | ".join(row) + " |")
        unstable_runs += [f"{name}: {r}" for r in e.get("unstable_runs", [])]
    lines.append("")
    lines.append(
        (
            "SR counts a run that came within the tolerances at any step; Held, one that ends within them. "
            if with_held
            else ""
        )
        + "SR counts a run the simulator reported unstable as a failure; FPE and FAE leave such runs out. "
        + ("Unstable runs: " + "; ".join(unstable_runs) + "." if unstable_runs else "No run was unstable.")
    )
    lines.append("")
    for name, e in entries.items():
        lines += [f"### {name}: per task", "", "| Task | Runs | SR (%) | FPE (cm) | FAE (°) |", "|:--|:-:|:-:|:-:|:-:|"]
        for task, m in e["tasks"].items():
            lines.append(
                f"| {task} | {m['runs']} | {_sr(m['sr'])} | {mean_std(m['fpe_mean'], m['fpe_std'])} | "
                f"{mean_std(m['fae_mean'], m['fae_std'])} |"
            )
        lines.append("")
    return "\n".join(lines)


def plot(results: dict, path: str | Path, title: str = "") -> None:
    """Bar plots of SR and FPE (+- std) per task for every entry, saved as PNG (atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    entries = results["entries"]
    tasks = sorted({t for e in entries.values() for t in e["tasks"]})
    if not tasks:
        return
    fig, axes = plt.subplots(2, 1, figsize=(max(6.0, 0.9 * len(tasks) * max(1, len(entries)) / 2 + 3), 7))
    width = 0.8 / max(1, len(entries))
    x = np.arange(len(tasks))
    for i, (name, e) in enumerate(entries.items()):
        sr = [e["tasks"].get(t, {}).get("sr", np.nan) for t in tasks]
        fpe = [e["tasks"].get(t, {}).get("fpe_mean", np.nan) for t in tasks]
        fstd = [e["tasks"].get(t, {}).get("fpe_std", np.nan) for t in tasks]
        axes[0].bar(x + i * width, sr, width, label=name)
        axes[1].bar(x + i * width, fpe, width, yerr=fstd, label=name, capsize=2)
    for ax, ylabel in zip(axes, ("SR (%)", "FPE (cm)")):
        ax.set_xticks(x + width * (len(entries) - 1) / 2)
        ax.set_xticklabels(tasks, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(ylabel)
    axes[0].legend(fontsize=8)
    if title:
        axes[0].set_title(title)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
