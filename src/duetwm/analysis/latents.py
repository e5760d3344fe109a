"""``duet analyze latents``: how much representations move per action step, encoded vs. predicted.

For every episode and view:

* each frozen encoder: ``mean |z_{t+1} - z_t|`` of consecutive (layer-normalised) feature maps;
* each world model: the same ground-truth curve in the model's latent space, and
  ``mean |zhat_{t+1} - z_t|`` between the encoded input and the action-conditioned prediction.

Curves are aggregated over episodes (mean and spread per step) and written as JSON, CSV and one
figure laid out like the paper's (columns: frozen encoders, then the predictors of each encoder;
rows: side, wrist).
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from duetwm.analysis.core import (
    aggregate_curves,
    consecutive_l1,
    ensure_out_dir,
    one_step_predictions,
    prediction_l1,
    save_figure,
)
from duetwm.analysis.episodes import AnalysisEpisode
from duetwm.analysis.sources import FeatureMemo, FeatureSource
from duetwm.core import VIEWS, write_text
from duetwm.encoders.base import channels_first
from duetwm.models.world_model import layer_norm_features


def _agg(curves: list[np.ndarray]) -> dict:
    a = aggregate_curves(curves)
    return {
        "per_episode": [np.asarray(c).tolist() for c in curves],
        "mean": a["mean"].tolist(),
        "std": a["std"].tolist(),
        "n": a["n"].tolist(),
    }


def latent_curves(
    episodes: list[AnalysisEpisode],
    encoders: list[FeatureSource],
    predictors: list[FeatureSource],
    normalize: bool = True,
    context: int = 1,
    device: str = "cpu",
    progress: bool = True,
) -> dict:
    """Compute every curve of the analysis; returns the JSON-able result (see :func:`run_latents`)."""
    cache = FeatureMemo()
    enc_curves = {s.label: {v: [] for v in VIEWS} for s in encoders}
    gt_curves = {s.label: {v: [] for v in s.views} for s in predictors}
    pred_curves = {s.label: {v: [] for v in s.views} for s in predictors}
    for ei, ep in enumerate(tqdm(episodes, desc="analyze latents", unit="episode", disable=not progress)):

        def feats(src, view, ep=ep, ei=ei):
            return cache.get(src.encoder, (ei, view), lambda: channels_first(ep.frames(view)))

        for src in encoders:
            for v in VIEWS:
                z = feats(src, v)  # [T, P, D]
                z = layer_norm_features(z) if normalize else z
                enc_curves[src.label][v].append(consecutive_l1(z).numpy())
        states = torch.from_numpy(ep.states).to(device)
        actions = torch.from_numpy(ep.actions).to(device)
        for src in predictors:
            z = src.model.latents({v: feats(src, v).to(device) for v in src.views})  # model space, [T, P, D]
            pred = one_step_predictions(src.model, z, states, actions, context=context)  # {v: [T-1, P, D]}
            for v in src.views:
                gt_curves[src.label][v].append(consecutive_l1(z[v]).cpu().numpy())
                pred_curves[src.label][v].append(prediction_l1(z[v][:-1], pred[v]).cpu().numpy())
    return {
        "episodes": [
            {"name": ep.name, "frames": ep.length, "fps": ep.fps, "rows": ep.rows.tolist()} for ep in episodes
        ],
        "distance": "mean absolute difference over patches and channels",
        "encoder_features": "layer-normalised" if normalize else "raw",
        "context_frames": context,
        "encoders": {
            s.label: {
                "name": s.encoder.name,
                "fingerprint": s.encoder.fingerprint(),
                "dim": s.encoder.dim,
                "patch_grid": list(s.encoder.patch_grid),
                "image_size": s.encoder.image_size,
                "curves": {v: _agg(c) for v, c in enc_curves[s.label].items()},
            }
            for s in encoders
        },
        "predictors": {
            s.label: {
                "checkpoint": s.checkpoint,
                "encoder": s.encoder_label,
                "encoder_fingerprint": s.encoder.fingerprint(),
                "views": list(s.views),
                "gt": {v: _agg(c) for v, c in gt_curves[s.label].items()},
                "pred": {v: _agg(c) for v, c in pred_curves[s.label].items()},
            }
            for s in predictors
        },
    }


def _csv_rows(result: dict):
    """(kind, label, encoder, view, series, step, mean, std, n) per aggregated point."""
    for label, e in result["encoders"].items():
        for v, c in e["curves"].items():
            for k in range(len(c["mean"])):
                yield ("encoder", label, label, v, "encoder", k, c["mean"][k], c["std"][k], c["n"][k])
    for label, p in result["predictors"].items():
        for series in ("gt", "pred"):
            for v, c in p[series].items():
                for k in range(len(c["mean"])):
                    yield ("predictor", label, p["encoder"], v, series, k, c["mean"][k], c["std"][k], c["n"][k])


def _episode_rows(result: dict):
    names = [e["name"] for e in result["episodes"]]
    for label, e in result["encoders"].items():
        for v, c in e["curves"].items():
            for name, curve in zip(names, c["per_episode"]):
                for k, x in enumerate(curve):
                    yield ("encoder", label, label, v, "encoder", name, k, x)
    for label, p in result["predictors"].items():
        for series in ("gt", "pred"):
            for v, c in p[series].items():
                for name, curve in zip(names, c["per_episode"]):
                    for k, x in enumerate(curve):
                        yield ("predictor", label, p["encoder"], v, series, name, k, x)


def _to_csv(header, rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def plot_latents(result: dict, out_base: Path) -> list[Path]:
    """The paper-style figure: rows side/wrist; columns frozen encoders, then predictors per encoder."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[str, list[str]] = {}
    for label, p in result["predictors"].items():
        groups.setdefault(p["encoder"], []).append(label)
    cols = ["encoders"] + list(groups)
    fig, axes = plt.subplots(len(VIEWS), len(cols), figsize=(4.2 * len(cols), 5.6), squeeze=False, sharex=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fps = result["episodes"][0]["fps"] if result["episodes"] else None
    n_ep = len(result["episodes"])

    def band(ax, c, color, label, style="-"):
        m, s = np.asarray(c["mean"]), np.asarray(c["std"])
        x = np.arange(len(m))
        ax.plot(x, m, style, color=color, label=label, lw=1.6)
        if n_ep > 1:
            ax.fill_between(x, m - s, m + s, color=color, alpha=0.2, lw=0)

    for r, view in enumerate(VIEWS):
        ax = axes[r, 0]
        for i, (label, e) in enumerate(result["encoders"].items()):
            band(ax, e["curves"][view], colors[i % len(colors)], label)
        ax.set_title(f"Frozen encoders — {view}" if r == 0 else view)
        for j, enc in enumerate(groups, start=1):
            ax = axes[r, j]
            drawn = False
            for i, label in enumerate(groups[enc]):
                p = result["predictors"][label]
                if view not in p["pred"]:
                    continue
                color = colors[i % len(colors)]
                gt_label = "encoded (ground truth)" if len(groups[enc]) == 1 else f"{label}: encoded"
                band(ax, p["gt"][view], "black" if len(groups[enc]) == 1 else color, gt_label, "--")
                band(ax, p["pred"][view], color, f"{label}: predicted")
                drawn = True
            if not drawn:
                ax.text(
                    0.5, 0.5, f"no {view} predictor", ha="center", va="center", transform=ax.transAxes, color="gray"
                )
            ax.set_title(f"Predictors ({enc}) — {view}" if r == 0 else view)
    for ax in axes.flat:
        ax.grid(alpha=0.3)
        if ax.has_data():
            ax.legend(fontsize=7, loc="best")
    for ax in axes[-1]:
        ax.set_xlabel(f"action step ({fps:g} FPS)" if fps else "action step")
    for ax in axes[:, 0]:
        ax.set_ylabel("mean L1 latent change")
    spread = f"mean ± std over {n_ep} episodes" if n_ep > 1 else "1 episode"
    fig.suptitle(f"Latent change per action step ({spread})", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out_base)


def run_latents(
    episodes: list[AnalysisEpisode],
    encoders: list[FeatureSource],
    predictors: list[FeatureSource],
    out_dir: str | Path,
    normalize: bool = True,
    context: int = 1,
    device: str = "cpu",
    progress: bool = True,
) -> dict:
    """Compute the curves and write ``latents.{json,csv,png,pdf}`` and ``latents_episodes.csv`` to ``out_dir``."""
    out = ensure_out_dir(out_dir)
    result = latent_curves(
        episodes, encoders, predictors, normalize=normalize, context=context, device=device, progress=progress
    )
    write_text(out / "latents.json", json.dumps(result, indent=1))
    write_text(
        out / "latents.csv",
        _to_csv(("kind", "label", "encoder", "view", "series", "step", "mean", "std", "n"), _csv_rows(result)),
    )
    write_text(
        out / "latents_episodes.csv",
        _to_csv(("kind", "label", "encoder", "view", "series", "episode", "step", "value"), _episode_rows(result)),
    )
    result["files"] = [str(p) for p in plot_latents(result, out / "latents")] + [
        str(out / n) for n in ("latents.json", "latents.csv", "latents_episodes.csv")
    ]
    return result
