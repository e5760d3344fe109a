"""The numbers of the embedding analyses, as pure functions on tensors.

Distances are mean absolute differences (an L1 norm divided by the number of entries), so curves of
encoders with different widths and grids are on comparable scales:

* latent change along an episode: ``c_t = mean |z_{t+1} - z_t|`` over patches and channels;
* predicted change: ``p_t = mean |zhat_{t+1} - z_t|`` where ``zhat_{t+1}`` is the action-conditioned
  prediction from frame ``t``;
* patch distance map: ``d(i) = mean_D |f_i - f_ref|`` for every patch ``i`` of a feature map.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from duetwm.core import atomic_path
from duetwm.errors import DataError


def consecutive_l1(z: torch.Tensor) -> torch.Tensor:
    """Latent change per step: ``[T, P, D] -> [T-1]``, ``mean |z[t+1] - z[t]|``."""
    if z.ndim != 3 or z.shape[0] < 2:
        raise DataError(f"consecutive_l1 needs features [T >= 2, P, D], got shape {tuple(z.shape)}")
    return (z[1:].float() - z[:-1].float()).abs().mean(dim=(1, 2))


def prediction_l1(z_in: torch.Tensor, z_pred: torch.Tensor) -> torch.Tensor:
    """Predicted change per step: inputs ``z_t`` and predictions ``zhat_{t+1}``, both ``[N, P, D]`` -> ``[N]``."""
    if z_in.shape != z_pred.shape or z_in.ndim != 3:
        raise DataError(
            f"prediction_l1 needs two [N, P, D] tensors of one shape, got {tuple(z_in.shape)} "
            f"and {tuple(z_pred.shape)}"
        )
    return (z_pred.float() - z_in.float()).abs().mean(dim=(1, 2))


def check_patch(patch: tuple[int, int], grid: tuple[int, int], where: str = "patch") -> int:
    """Row-major token index of grid cell ``(row, col)``; :class:`DataError` if it lies outside ``grid``."""
    r, c = patch
    h, w = grid
    if not (0 <= r < h and 0 <= c < w):
        raise DataError(
            f"{where} (row {r}, col {c}) lies outside the {h}x{w} patch grid " f"(rows 0..{h - 1}, cols 0..{w - 1})"
        )
    return r * w + c


def pixel_to_patch(xy: tuple[float, float], frame_hw: tuple[int, int], grid: tuple[int, int]) -> tuple[int, int]:
    """Grid cell ``(row, col)`` covering pixel ``(x, y)`` of a frame of size ``(H, W)`` squashed onto ``grid``."""
    x, y = xy
    H, W = frame_hw
    if not (0 <= x < W and 0 <= y < H):
        raise DataError(f"pixel (x {x}, y {y}) lies outside the {W}x{H} frame")
    return int(y * grid[0] // H), int(x * grid[1] // W)


def patch_distance_map(ref: torch.Tensor, feats: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """Distance of a reference feature ``[D]`` to every patch of ``feats [P, D]`` -> map ``[h, w]``."""
    h, w = grid
    if feats.ndim != 2 or feats.shape[0] != h * w or ref.shape != feats.shape[1:]:
        raise DataError(
            f"patch_distance_map: feats {tuple(feats.shape)} and ref {tuple(ref.shape)} do not fit " f"a {h}x{w} grid"
        )
    return (feats.float() - ref.float()).abs().mean(dim=-1).reshape(h, w)


def patch_maps(
    z_t: torch.Tensor,
    z_t1: torch.Tensor,
    patch: tuple[int, int],
    grid: tuple[int, int],
    z_pred: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Maps of the reference patch of ``z_t [P, D]`` to ``z_t``, ``z_t1`` and optionally ``z_pred``: ``{key: [h, w]}``."""
    i = check_patch(patch, grid)
    ref = z_t[i]
    out = {"t": patch_distance_map(ref, z_t, grid), "t1": patch_distance_map(ref, z_t1, grid)}
    if z_pred is not None:
        out["pred_t1"] = patch_distance_map(ref, z_pred, grid)
    return out


def aggregate_curves(curves: list[np.ndarray]) -> dict[str, np.ndarray]:
    """Mean, standard deviation and count per step over episodes of possibly different lengths.

    Curves are aligned at step 0; a step is averaged over the episodes long enough to have it.
    Returns ``{"mean": [L], "std": [L], "n": [L]}`` with ``L`` the longest curve.
    """
    if not curves:
        raise DataError("aggregate_curves: no curves")
    L = max(len(c) for c in curves)
    stack = np.full((len(curves), L), np.nan)
    for i, c in enumerate(curves):
        stack[i, : len(c)] = np.asarray(c, dtype=np.float64)
    n = np.sum(~np.isnan(stack), axis=0)
    mean = np.nanmean(stack, axis=0)
    std = np.sqrt(np.nanmean((stack - mean) ** 2, axis=0))  # population std; 0 for a single episode
    return {"mean": mean, "std": std, "n": n}


def ensure_out_dir(path) -> Path:
    """Create the output directory ``path``; a clear :class:`DataError` if it is a file or cannot be made."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise DataError(f"--out {str(out)!r} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DataError(f"cannot create output directory {str(out)!r}: {e}") from None
    return out


def sample_rows(length: int, rate: float, fps: float | None) -> np.ndarray:
    """Rows of an episode recorded at ``rate`` Hz sampled at ``fps`` on its control clock.

    The stride is ``round(rate / fps)`` rows, as the training clips use (15 Hz at 4 FPS: every 4th row);
    ``fps=None`` (or ``fps >= rate``) keeps every row.
    """
    if length < 1:
        raise DataError(f"episode has no frames (length {length})")
    if fps is not None and fps <= 0:
        raise DataError(f"fps must be > 0, got {fps}")
    stride = 1 if fps is None or fps >= rate else max(1, int(round(rate / fps)))
    return np.arange(0, length, stride, dtype=np.int64)


@torch.no_grad()
def one_step_predictions(
    model,
    z: dict[str, torch.Tensor],
    states: torch.Tensor,
    actions: torch.Tensor,
    context: int = 1,
    batch_size: int = 64,
) -> dict[str, torch.Tensor]:
    """Action-conditioned prediction of every next frame of an episode.

    Args:
        model: a world model with ``views`` and ``forward_clip(z {view: [B, T, P, D]}, states [B, T, 7],
            actions [B, T-1, 7]) -> {view: [B, T-1, P, D]}`` (block-causal, model-space latents).
        z: model-space latents ``{view: [T, P, D]}`` of the sampled episode frames.
        states: ``[T, 7]``; actions: ``[T-1, 7]`` between consecutive sampled frames.
        context: frames of history each prediction sees (1 = from frame t alone, as the planner does).
        batch_size: windows per forward call.

    Returns ``{view: [T-1, P, D]}``: entry t is the prediction of frame t+1 from frames
    ``max(0, t-context+1) .. t`` and the actions between them.
    """
    if context < 1:
        raise DataError(f"context must be >= 1 frame, got {context}")
    views = tuple(model.views)
    T = states.shape[0]
    if actions.shape[0] != T - 1:
        raise DataError(f"{T} states need {T - 1} actions, got {actions.shape[0]}")
    for v in views:
        if v not in z or z[v].shape[0] != T:
            raise DataError(f"latents for view {v!r} missing or not {T} frames long")
    preds: dict[str, list] = {v: [None] * (T - 1) for v in views}
    by_len: dict[int, list[int]] = {}
    for t in range(T - 1):
        start = max(0, t - context + 1)
        by_len.setdefault(t + 2 - start, []).append(t)
    for L, ts in by_len.items():
        for i in range(0, len(ts), batch_size):
            chunk = ts[i : i + batch_size]
            starts = [t + 2 - L for t in chunk]
            zw = {v: torch.stack([z[v][s : s + L] for s in starts]) for v in views}  # [b, L, P, D]
            sw = torch.stack([states[s : s + L] for s in starts])  # [b, L, 7]
            aw = torch.stack([actions[s : s + L - 1] for s in starts])  # [b, L-1, 7]
            out = model.forward_clip(zw, sw, aw)  # {view: [b, L-1, P, D]}
            for v in views:
                for j, t in enumerate(chunk):
                    preds[v][t] = out[v][j, -1].float()
    return {v: torch.stack(preds[v]) for v in views}


def save_figure(fig, out_base: Path) -> list[Path]:
    """Write a matplotlib figure as ``out_base.png`` and ``out_base.pdf`` atomically, then close it."""
    import matplotlib.pyplot as plt

    paths = []
    for ext in ("png", "pdf"):
        path = Path(out_base).with_suffix(f".{ext}")
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=150)
        paths.append(path)
    plt.close(fig)
    return paths
