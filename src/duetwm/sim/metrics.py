"""Success and error metrics of the benchmark, defined once (unit-tested in tests/sim).

- Position error: Euclidean distance between the end-effector and the goal position (metres).
- Orientation error: ``2 * acos(|q_e . q_g|)`` between end-effector and goal quaternions (radians).
- A stage succeeds if at some step within its budget the errors are within its tolerances (and, for
  stages that need it, the target object is held). FPE / FAE are the errors at the stage's last step,
  whatever happened before.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def within(pos_err: float, ori_err: float, pos_tol: float, ori_tol: float | None) -> bool:
    """The success test of one step: position within ``pos_tol`` and, if given, orientation within ``ori_tol``."""
    return pos_err <= pos_tol and (ori_tol is None or ori_err <= ori_tol)


@dataclass
class StageTracker:
    """Tracks one stage: per-step errors, first success step, final errors."""

    name: str
    steps: int
    pos_tol: float
    ori_tol: float | None
    needs_grasp: bool = False
    pos_errors: list[float] = field(default_factory=list)
    ori_errors: list[float] = field(default_factory=list)
    success_step: int | None = None

    def update(self, pos_err: float, ori_err: float, grasped: bool = False) -> bool:
        """Record one step; returns whether this step satisfies the stage."""
        self.pos_errors.append(float(pos_err))
        self.ori_errors.append(float(ori_err))
        ok = within(pos_err, ori_err, self.pos_tol, self.ori_tol) and (grasped or not self.needs_grasp)
        if ok and self.success_step is None:
            self.success_step = len(self.pos_errors)
        return ok

    @property
    def done(self) -> bool:
        return len(self.pos_errors) >= self.steps

    @property
    def success(self) -> bool:
        return self.success_step is not None

    def summary(self) -> dict:
        return {
            "stage": self.name,
            "success": self.success,
            "success_step": self.success_step,
            "steps": len(self.pos_errors),
            "fpe": self.pos_errors[-1] if self.pos_errors else float("nan"),
            "fae": self.ori_errors[-1] if self.ori_errors else float("nan"),
            "min_pos_error": min(self.pos_errors) if self.pos_errors else float("nan"),
        }


def aggregate(results: list[dict]) -> dict:
    """Suite-level numbers from episode summaries (``{"stages": [stage summaries], ...}``).

    Returns the success rate of each stage name, the rate of full success (every stage), mean and
    median FPE / FAE of the final stage, in metres / degrees.
    """
    if not results:
        return {"episodes": 0}
    out: dict = {"episodes": len(results)}
    names = [s["stage"] for s in results[0]["stages"]]
    for i, n in enumerate(names):
        out[f"success/{n}"] = float(np.mean([r["stages"][i]["success"] for r in results]))
    out["success"] = float(np.mean([all(s["success"] for s in r["stages"]) for r in results]))
    fpe = np.array([r["stages"][-1]["fpe"] for r in results])
    fae = np.degrees(np.array([r["stages"][-1]["fae"] for r in results]))
    out.update(
        fpe_mean=float(fpe.mean()),
        fpe_median=float(np.median(fpe)),
        fae_mean_deg=float(fae.mean()),
        fae_median_deg=float(np.median(fae)),
    )
    return out
