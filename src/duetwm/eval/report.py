"""``report.html`` next to ``results.md``: the tables, the plot, and for every episode its video (if recorded)
and its per-step curves, each linked from the table rows. One self-contained page (inline SVG, no scripts
from elsewhere) that any browser opens from the results folder.
"""

from __future__ import annotations

import html
import json
import math
from pathlib import Path

from duetwm.core import write_text
from duetwm.eval.tables import mean_std, run_path, sr_interval

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 1.5em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
.ok { color: #15803d; } .fail { color: #b91c1c; }
.episode { border-top: 1px solid #ddd; padding: 0.6em 0; display: flex; gap: 1.5em; align-items: flex-start; }
.episode h3 { margin: 0 0 0.3em; font-size: 1em; }
video { max-width: 640px; background: #000; }
"""


def _anchor(entry: str, task: str, run: int | None = None) -> str:
    key = f"{entry}--{task}" + ("" if run is None else f"--{run}")
    return "ep-" + "".join(c if c.isalnum() or c in "-_." else "_" for c in key)


def _curve_svg(log: list[dict], width: int = 360, height: int = 140) -> str:
    """Per-step planning cost (blue, when the policy plans) and position error (orange, cm) as inline SVG."""
    series = []
    costs = [s.get("cost") for s in log]
    if any(isinstance(c, (int, float)) for c in costs):
        series.append(("cost", "#2563eb", [c if isinstance(c, (int, float)) else math.nan for c in costs]))
    series.append(("position error (cm)", "#ea580c", [100.0 * float(s["position_error"]) for s in log]))
    pad = 24
    parts = [f'<svg class="curve" width="{width}" height="{height}" viewBox="0 0 {width} {height}">']
    parts.append(
        f'<rect x="{pad}" y="4" width="{width - pad - 4}" height="{height - pad - 4}" fill="none" stroke="#999"/>'
    )
    n = max(len(log), 2)
    for i, (name, colour, ys) in enumerate(series):
        finite = [y for y in ys if math.isfinite(y)]
        if not finite:
            continue
        lo, hi = min(finite), max(finite)
        span = (hi - lo) or 1.0
        pts = " ".join(
            f"{pad + (width - pad - 4) * k / (n - 1):.1f},{4 + (height - pad - 4) * (1 - (y - lo) / span):.1f}"
            for k, y in enumerate(ys)
            if math.isfinite(y)
        )
        parts.append(f'<polyline data-series="{html.escape(name)}" fill="none" stroke="{colour}" points="{pts}"/>')
        parts.append(
            f'<text x="{pad + 4}" y="{height - 6 - 12 * i}" font-size="10" fill="{colour}">'
            f"{html.escape(name)}: {lo:.3g} .. {hi:.3g}</text>"
        )
    parts.append("</svg>")
    return "".join(parts)


def _metric_cells(m: dict) -> str:
    return f"<td>{m['runs']}</td><td>{sr_interval(m)}</td><td>{mean_std(m['fpe_mean'], m['fpe_std'])}</td><td>{mean_std(m['fae_mean'], m['fae_std'])}</td>"


def write_report(out: Path, results: dict, title: str = "") -> Path:
    """Write ``OUT/report.html`` from ``results`` (what ``results.json`` holds) and the per-run files."""
    out = Path(out)
    e = html.escape
    head = "<th>entry</th><th>runs</th><th>SR [95% CI]</th><th>FPE (cm)</th><th>FAE (deg)</th>"
    body = [f"<h1>{e(title or 'duet eval')}</h1>", "<h2>Overall</h2>", f"<table id='overall'><tr>{head}</tr>"]
    for name, ent in results["entries"].items():
        first = next(iter(ent["tasks"]), "")
        body.append(f"<tr><td><a href='#{_anchor(name, first)}'>{e(name)}</a></td>{_metric_cells(ent['overall'])}</tr>")
    body.append("</table>")
    if (out / "results.png").is_file():
        body.append("<img src='results.png' alt='SR and FPE per task' style='max-width: 100%'>")
    body += ["<h2>Per task</h2>", f"<table id='tasks'><tr><th>task</th>{head}</tr>"]
    for name, ent in results["entries"].items():
        for task, m in ent["tasks"].items():
            link = f"<a href='#{_anchor(name, task)}'>{e(task)}</a>"
            body.append(f"<tr><td>{link}</td><td style='text-align:left'>{e(name)}</td>{_metric_cells(m)}</tr>")
    body.append("</table>")
    body.append("<h2>Episodes</h2>")
    for name, ent in results["entries"].items():
        for task in ent["tasks"]:
            body.append(f"<h3 id='{_anchor(name, task)}'>{e(name)} / {e(task)}</h3>")
            per_task = results.get("runs_per_task", 0)
            for run in range(per_task[name] if isinstance(per_task, dict) else int(per_task)):
                p = run_path(out, name, task, run)
                if not p.is_file():  # not run yet (another shard, or interrupted)
                    continue
                rec = json.loads(p.read_text())
                ok = bool(rec.get("success"))
                video = p.with_suffix(".mp4")
                media = (
                    f"<video controls muted preload='metadata' src='{e(video.relative_to(out).as_posix())}'></video>"
                    if video.is_file()
                    else "<p>(no video: <code>--video all</code> records every run)</p>"
                )
                body.append(
                    f"<div class='episode' id='{_anchor(name, task, run)}'><div><h3>run {run}: "
                    f"<span class='{'ok' if ok else 'fail'}'>{'success' if ok else 'failure'}</span></h3>"
                    f"<p>seed {rec.get('seed')}, {rec.get('steps')} steps, FPE "
                    f"{100 * float(rec.get('final_position_error', math.nan)):.1f} cm, FAE "
                    f"{float(rec.get('final_orientation_error', math.nan)):.1f} deg</p>"
                    f"{_curve_svg(rec.get('log') or [])}</div>{media}</div>"
                )
    page = (
        f"<!doctype html><html><head><meta charset='utf-8'><title>{e(title or 'duet eval')}</title>"
        f"<style>{_STYLE}</style></head><body>{''.join(body)}</body></html>\n"
    )
    write_text(out / "report.html", page)
    return out / "report.html"
