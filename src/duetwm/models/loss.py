"""The dual-view prediction loss (paper eq. 4).

For every view v of the model:

* ``v/tf`` (teacher forcing): mean absolute error between the one-step predictions of frames
  2..T (each made from the true latents of frames 1..t) and the true latents of frames 2..T;
* ``v/ar`` (autoregressive): starting from the true first frame, the model predicts K = ``ar_steps``
  frames feeding its own predictions back (in DUET through the cross-view blocks again); mean absolute
  error against the true frames 2..K+1.

"Mean" is over every element (frames, patches, channels, batch), i.e. eq. 4's ``1/(T-1) sum_t`` and
``1/K sum_k`` with ``||.||_1`` taken as the per-element mean (``model.loss_norm: l2``, an option of ours,
takes the mean squared error instead). The total is the sum over views of
``tf + ar``. The AR steps condition on the clip's recorded states (the true proprioception), as
V-JEPA 2-AC does; gradients flow through the fed-back predictions.
"""

from __future__ import annotations

import torch

from duetwm.errors import DataError


def prediction_loss(
    model,
    z: dict[str, torch.Tensor],
    states: torch.Tensor,
    actions: torch.Tensor,
    ar_steps: int | None = None,
    detach_terms: bool = True,
):
    """Eq. 4 for a batch of clips.

    Args:
        model: a world model (``forward_clip`` and ``rollout_teacher_states``).
        z: ``{view: [B, T, P, D]}`` latents in model space (``model.latents`` applied).
        states: ``[B, T, 7]``; actions: ``[B, T-1, 7]``.
        ar_steps: K (default ``model.cfg.ar_steps``).
        detach_terms: return the per-term values detached (for logging without holding the graph).
    Returns:
        ``(total, {"side/tf": ..., "side/ar": ..., "wrist/tf": ..., "wrist/ar": ...})`` (the views the
        model has), scalar tensors.
    """
    K = model.cfg.ar_steps if ar_steps is None else ar_steps
    T = states.shape[1]
    if T - 1 < K:
        raise DataError(f"the loss needs clips of at least ar_steps + 1 = {K + 1} frames, got T={T}")
    pred_tf = model.forward_clip(z, states, actions)  # {v: [B, T-1, P, D]}
    z0 = {v: z[v][:, 0] for v in model.views}
    pred_ar = model.rollout_teacher_states(z0, states[:, :K], actions[:, :K])  # {v: [B, K, P, D]}
    dist = torch.abs if model.cfg.loss_norm == "l1" else torch.square
    total = 0.0
    terms = {}
    for v in model.views:
        tf = dist(pred_tf[v] - z[v][:, 1:]).mean()
        ar = dist(pred_ar[v] - z[v][:, 1 : K + 1]).mean()
        total = total + tf + ar
        terms[f"{v}/tf"] = tf.detach() if detach_terms else tf
        terms[f"{v}/ar"] = ar.detach() if detach_terms else ar
    return total, terms
