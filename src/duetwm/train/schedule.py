"""The paper's learning-rate schedule: linear warm-up, constant, linear anneal to zero.

``lr(step)`` for optimiser step ``step`` (0-based, the step about to be taken):

* ``step < warmup_steps``: linear from ``warmup_start_lr`` (step 0) towards ``lr`` (reached at ``warmup_steps``);
* constant ``lr`` until ``total_steps - anneal_steps``;
* then linear from ``lr`` down to 0, reached at ``total_steps``.

The schedule is a pure function of the step and always uses the configured total (``train.steps``),
never a ``--max-steps`` cut-off, so a short run is an exact prefix of the full one and resumes exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

from duetwm.errors import check


def lr_at(
    step: int, *, lr: float, warmup_start_lr: float, warmup_steps: int, anneal_steps: int, total_steps: int
) -> float:
    """Learning rate of optimiser step ``step`` (see the module docstring)."""
    return Schedule(lr, warmup_start_lr, warmup_steps, anneal_steps, total_steps).lr_at(step)


@dataclass
class Schedule:
    """``lr_at`` bound to a config; callable as a ``torch.optim.lr_scheduler.LambdaLR`` multiplier.

    ``LambdaLR`` multiplies each parameter group's initial lr (``train.lr``) by ``self(step)``; the
    object is a plain dataclass so that the scheduler's ``state_dict`` can be saved in checkpoints.
    """

    lr: float
    warmup_start_lr: float
    warmup_steps: int
    anneal_steps: int
    total_steps: int

    @classmethod
    def from_config(cls, train_cfg) -> "Schedule":
        return cls(
            lr=train_cfg.lr,
            warmup_start_lr=train_cfg.warmup_start_lr,
            warmup_steps=train_cfg.warmup_steps,
            anneal_steps=train_cfg.anneal_steps,
            total_steps=train_cfg.steps,
        )

    def lr_at(self, step: int) -> float:
        """Learning rate of optimiser step ``step`` (see the module docstring)."""
        check(step >= 0, "step", step, "must be >= 0")
        if step < self.warmup_steps:
            return self.warmup_start_lr + (self.lr - self.warmup_start_lr) * step / self.warmup_steps
        if self.anneal_steps > 0 and step >= self.total_steps - self.anneal_steps:
            return self.lr * max(0.0, (self.total_steps - step) / self.anneal_steps)
        return self.lr

    def __call__(self, step: int) -> float:
        return self.lr_at(step) / self.lr
