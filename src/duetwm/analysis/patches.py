"""``duet analyze patches``: patch-wise L1 correspondence maps of one reference patch.

A reference patch of the feature map at time ``t`` is compared with every patch of the maps at ``t``,
``t+1`` and (for a world model) the action-conditioned prediction of ``t+1``. Low distance = similar
features. Each row of the figure is one feature source (a frozen encoder in its layer-normalised
feature space, or a world model in its latent space), drawn over the frames resized to that
encoder's input, whatever its grid (14x14 for DINOv3 at 224 px, 16x16 for V-JEPA 2 at 256 px).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from duetwm.analysis.core import (
    check_patch,
    ensure_out_dir,
    one_step_predictions,
    patch_maps,
    pixel_to_patch,
    save_figure,
)
from duetwm.analysis.episodes import AnalysisEpisode, check_view
from duetwm.analysis.sources import FeatureSource
from duetwm.core import atomic_path, write_json
from duetwm.data.video import resize_frames
from duetwm.encoders.base import channels_first
from duetwm.errors import DataError
from duetwm.models.world_model import layer_norm_features


def check_time(t: int, ep: AnalysisEpisode) -> int:
    """``t`` must have a next frame: ``0 <= t <= T-2`` of the sampled episode."""
    if not (0 <= t < ep.length - 1):
        last = "its last frame, which has no t+1" if t == ep.length - 1 else "outside it"
        raise DataError(
            f"t={t} is {last}: episode {ep.name!r} has {ep.length} sampled frames, so t must be in "
            f"0..{ep.length - 2}"
        )
    return t


def source_patch(
    src: FeatureSource, patch: tuple[int, int] | None, pixel: tuple[float, float] | None, frame_hw: tuple[int, int]
) -> tuple[int, int]:
    """The grid cell of ``src`` for a ``(row, col)`` patch or an ``(x, y)`` pixel of the original frame."""
    grid = tuple(src.encoder.patch_grid)
    if (patch is None) == (pixel is None):
        raise DataError("give exactly one of patch (ROW,COL) or pixel (X,Y)")
    cell = tuple(patch) if patch is not None else pixel_to_patch(pixel, frame_hw, grid)
    check_patch(cell, grid, where=f"patch for {src.label}")
    return cell


def patch_analysis(
    ep: AnalysisEpisode,
    t: int,
    view: str,
    sources: list[FeatureSource],
    patch: tuple[int, int] | None = None,
    pixel: tuple[float, float] | None = None,
    normalize: bool = True,
    context: int = 1,
    device: str = "cpu",
) -> list[dict]:
    """Distance maps per source: ``[{"label", "grid", "patch", "maps": {"t", "t1"[, "pred_t1"]}, ...}]``."""
    check_view(view)
    check_time(t, ep)
    frames = ep.frames(view)
    frame_hw = tuple(frames.shape[1:3])
    for src in sources:  # validate every argument before any encoder runs
        if src.model is not None and view not in src.views:
            raise DataError(f"{src.label} predicts only the {list(src.views)} view(s), not {view!r}")
        source_patch(src, patch, pixel, frame_hw)
    results = []
    for src in sources:
        cell = source_patch(src, patch, pixel, frame_hw)
        grid = tuple(src.encoder.patch_grid)
        if src.model is None:
            z = src.encoder.encode(channels_first(frames[t : t + 2])).cpu()  # [2, P, D]
            z = layer_norm_features(z) if normalize else z
            maps = patch_maps(z[0], z[1], cell, grid)
        else:
            s = max(0, t - context + 1)
            views = src.views
            feats = {v: src.encoder.encode(channels_first(ep.frames(v)[s : t + 2])).to(device) for v in views}
            zm = src.model.latents(feats)  # {v: [L, P, D]}
            states = torch.from_numpy(ep.states[s : t + 2]).to(device)
            actions = torch.from_numpy(ep.actions[s : t + 1]).to(device)
            pred = one_step_predictions(src.model, zm, states, actions, context=context)  # {v: [L-1, P, D]}
            maps = patch_maps(zm[view][-2].cpu(), zm[view][-1].cpu(), cell, grid, z_pred=pred[view][-1].cpu())
        size = src.encoder.image_size
        results.append(
            {
                "label": src.label,
                "encoder": src.encoder.name,
                "checkpoint": src.checkpoint,
                "grid": grid,
                "patch": cell,
                "image_size": size,
                "frames": resize_frames(frames[t : t + 2], size, channels="last").numpy(),
                "maps": {k: m.numpy() for k, m in maps.items()},
            }
        )
    return results


def plot_patches(results: list[dict], ep_name: str, t: int, view: str, out_base: Path) -> list[Path]:
    """Rows: feature sources; columns: frame t (patch marked), frame t+1, d(t), d(t+1), d(predicted t+1)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    titles = [f"frame t={t}", f"frame t+1={t + 1}", "L1 to patch @ t", "L1 @ t+1", "L1 @ predicted t+1"]
    fig, axes = plt.subplots(
        len(results), 5, figsize=(14, 2.9 * len(results) + 0.4), squeeze=False, layout="constrained"
    )
    for r, res in enumerate(results):
        S, (h, w), (pr, pc) = res["image_size"], res["grid"], res["patch"]
        maps = res["maps"]
        vmin = min(float(m.min()) for m in maps.values())
        vmax = max(float(m.max()) for m in maps.values())
        mark = dict(xy=(pc * S / w, pr * S / h), width=S / w, height=S / h, fill=False, ec="red", lw=1.5)
        for c in range(5):
            ax = axes[r, c]
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(titles[c], fontsize=9)
            if c < 2:
                ax.imshow(res["frames"][c])
                if c == 0:
                    ax.add_patch(Rectangle(**mark))
                continue
            key = ("t", "t1", "pred_t1")[c - 2]
            if key not in maps:
                ax.axis("off")
                continue
            ax.imshow(res["frames"][0 if key == "t" else 1], alpha=0.55)
            im = ax.imshow(
                maps[key],
                extent=(0, S, S, 0),
                cmap="viridis",
                vmin=vmin,
                vmax=vmax,
                alpha=0.75,
                interpolation="nearest",
            )
            ax.add_patch(Rectangle(**mark))
        fig.colorbar(im, ax=list(axes[r, 2:]), fraction=0.02, pad=0.01, label="mean L1")
        axes[r, 0].set_ylabel(f"{res['label']}\n{h}x{w} patches", fontsize=8)
    fig.suptitle(f"Patch-wise L1 distances, {view} view, episode {ep_name}", fontsize=10)
    return save_figure(fig, out_base)


def run_patches(
    ep: AnalysisEpisode,
    t: int,
    view: str,
    sources: list[FeatureSource],
    out_dir: str | Path,
    patch: tuple[int, int] | None = None,
    pixel: tuple[float, float] | None = None,
    normalize: bool = True,
    context: int = 1,
    device: str = "cpu",
) -> dict:
    """Compute the maps and write ``patches.{png,pdf,npz,json}`` to ``out_dir``; returns the JSON summary."""
    if not sources:
        raise DataError("no encoder or checkpoint to analyse")
    out = ensure_out_dir(out_dir)
    results = patch_analysis(
        ep, t, view, sources, patch=patch, pixel=pixel, normalize=normalize, context=context, device=device
    )
    arrays = {}
    for res in results:
        for k, m in res["maps"].items():
            arrays[f"{res['label']}/{k}"] = m.astype(np.float32)
        arrays[f"{res['label']}/frames"] = res["frames"]
        arrays[f"{res['label']}/patch"] = np.asarray(res["patch"], dtype=np.int64)
    with atomic_path(out / "patches.npz") as tmp:
        np.savez_compressed(tmp, **arrays)
    files = [str(p) for p in plot_patches(results, ep.name, t, view, out / "patches")]
    summary = {
        "episode": ep.name,
        "t": t,
        "view": view,
        "frames": ep.length,
        "fps": ep.fps,
        "distance": "mean absolute difference over channels",
        "encoder_features": "layer-normalised" if normalize else "raw",
        "sources": [
            {
                "label": r["label"],
                "encoder": r["encoder"],
                "checkpoint": r["checkpoint"],
                "grid": list(r["grid"]),
                "patch": list(r["patch"]),
                "image_size": r["image_size"],
                "maps": {
                    k: {
                        "min": float(m.min()),
                        "max": float(m.max()),
                        "mean": float(m.mean()),
                        "at_patch": float(m[r["patch"][0], r["patch"][1]]),
                        "argmin_excluding_patch": _argmin_excluding(m, r["patch"]),
                    }
                    for k, m in r["maps"].items()
                },
            }
            for r in results
        ],
        "files": files + [str(out / "patches.npz"), str(out / "patches.json")],
    }
    write_json(out / "patches.json", summary, indent=1)
    return summary


def _argmin_excluding(m: np.ndarray, patch) -> list[int]:
    m = m.astype(np.float64).copy()
    m[patch[0], patch[1]] = np.inf
    return [int(i) for i in np.unravel_index(int(np.argmin(m)), m.shape)]
