"""Statistics a reviewer can trust: Wilson intervals for success rates and exact paired tests.

Every entry of an evaluation meets the same scenes and the same CEM noise (the shared per-run seed),
so two entries are compared run by run:

- success: McNemar's exact test on the discordant pairs (runs one entry solved and the other did not),
  i.e. a two-sided binomial sign test of ``b`` against ``b + c`` at p = 1/2;
- final position error: wins / losses / ties per run (a tie is a difference below ``tie_cm``) and the
  exact sign test on wins against losses.

A study pooled over training runs is a crossed design: every training run meets the same scenes. Its
runs are not independent draws, so :func:`crossed_bootstrap` resamples training runs and scenes
separately (the two-way "pigeonhole" bootstrap of Owen, 2007) for intervals that carry both spreads.
"""

from __future__ import annotations

import math

Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """95% Wilson score interval of a success rate, in percent; ``(nan, nan)`` for ``n = 0``."""
    if n <= 0:
        return math.nan, math.nan
    if not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: successes={successes} must be in [0, n={n}]")
    p = successes / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return 100.0 * max(0.0, centre - half), 100.0 * min(1.0, centre + half)


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact binomial p-value of ``wins`` against ``wins + losses`` trials at p = 1/2 (1.0 if none)."""
    n = wins + losses
    if n == 0:
        return 1.0
    k = min(wins, losses)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """McNemar's exact test from the discordant counts (runs only A solved, runs only B solved)."""
    return sign_test(only_a, only_b)


def crossed_bootstrap(values, draws: int = 4000, seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Percentile interval, in percent, of the mean of ``values [training runs, scenes]`` when both the
    training runs and the scenes are samples: each draw takes K of the K rows and S of the S columns with
    replacement, independently, and averages the K x S cells they select.

    ``values`` holds 1 / 0 for success (the mean is a success rate) or, for two entries met run by run,
    success differences in {-1, 0, 1} (the mean is the difference of their rates). With one row this is
    the ordinary bootstrap over scenes. Seeded, so a table is reproducible. NaN cells are not allowed:
    every training run must meet every scene.
    """
    import numpy as np

    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2 or v.size == 0:
        raise ValueError(
            f"crossed_bootstrap: values must be a non-empty [training runs, scenes] table, got shape {v.shape}"
        )
    if not np.all(np.isfinite(v)):
        raise ValueError("crossed_bootstrap: every training run must meet every scene (the table has NaN cells)")
    if not 0.0 < level < 1.0:
        raise ValueError(f"crossed_bootstrap: level must be in (0, 1), got {level}")
    k, s = v.shape
    rng = np.random.default_rng(seed)
    # a draw's mean is w_r^T V w_c / (K S), with w_r, w_c how often each row / column was drawn
    w_r = np.stack([np.bincount(i, minlength=k) for i in rng.integers(k, size=(draws, k))])
    w_c = np.stack([np.bincount(j, minlength=s) for j in rng.integers(s, size=(draws, s))])
    means = np.einsum("dk,ks,ds->d", w_r, v, w_c) / (k * s)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return 100.0 * float(lo), 100.0 * float(hi)


def paired_comparison(a: dict, b: dict, tie_cm: float = 0.5) -> dict:
    """Compare two entries run by run.

    Args:
        a, b: ``{run_key: record}`` with ``success`` and ``final_position_error`` (m); only keys both
            have are compared (the same case, run and seed).
        tie_cm: FPE differences below this many centimetres count as ties.
    Returns:
        ``{"pairs", "both", "only_a", "only_b", "neither", "mcnemar_p", "fpe_wins", "fpe_losses",
        "fpe_ties", "fpe_sign_p"}`` ("wins" = A's final position error is lower).
    """
    keys = sorted(set(a) & set(b))
    both = only_a = only_b = neither = wins = losses = ties = 0
    for k in keys:
        sa, sb = bool(a[k]["success"]), bool(b[k]["success"])
        both += sa and sb
        only_a += sa and not sb
        only_b += sb and not sa
        neither += not sa and not sb
        d = 100.0 * (float(a[k]["final_position_error"]) - float(b[k]["final_position_error"]))
        if abs(d) < tie_cm:
            ties += 1
        elif d < 0:
            wins += 1
        else:
            losses += 1
    return {
        "pairs": len(keys),
        "both": both,
        "only_a": only_a,
        "only_b": only_b,
        "neither": neither,
        "mcnemar_p": mcnemar_exact(only_a, only_b),
        "fpe_wins": wins,
        "fpe_losses": losses,
        "fpe_ties": ties,
        "fpe_sign_p": sign_test(wins, losses),
    }
