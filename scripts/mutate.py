#!/usr/bin/env python
"""Mutation check: break the code on purpose, one change at a time, and see whether the tests notice.

Each entry of ``MUTATIONS`` names a file under ``src/``, an exact snippet of it, its replacement and
the test node ids that should catch the change. For each one the script copies ``src/`` to a temporary
folder, applies the replacement there (the working tree is never touched), runs the named tests with
that copy first on ``PYTHONPATH`` and records

- ``caught``: the tests failed (pytest exit status 1),
- ``SURVIVED``: they all passed, a mistake the suite does not see,
- ``ERROR``: pytest could not run them (collection error, unknown node id, ...).

It prints a caught / survived table and exits with status 1 when anything survived or errored. Before
the mutations it runs all named tests once on the unmodified sources (``--no-baseline`` skips that):
a test that already fails cannot catch anything.

Every snippet must occur exactly once in the current source; the script stops with a message naming
the mutation otherwise (the code changed: update the entry). Not part of CI: each mutation runs its
tests in a fresh interpreter (about half an hour for the whole list on two CPU cores).

    python scripts/mutate.py             # every mutation
    python scripts/mutate.py -k warm     # those whose name contains "warm"
    python scripts/mutate.py --list      # names, files and tests only
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "src"


@dataclass(frozen=True)
class Mutation:
    name: str
    file: str  # relative to src/
    original: str  # exact snippet, found exactly once
    replacement: str
    tests: tuple[str, ...]  # pytest node ids, relative to the repository root


MUTATIONS = [
    # --- the survivors of the first mutation run (issue 14) ------------------------------------------
    Mutation(
        "cross-view: queries and keys/values swapped",
        "duetwm/models/crossview.py",
        "x = {v: self.stacks[v][i](x[v], x[self.other(v)]) for v in self.views}",
        "x = {v: self.stacks[v][i](x[self.other(v)], x[v]) for v in self.views}",
        ("tests/models/test_models_crossview.py",),
    ),
    Mutation(
        "cost: zero-action baseline over 1 step, not H",
        "duetwm/plan/costs.py",
        "zero = torch.zeros(1, horizon, 7, dtype=torch.float32)",
        "zero = torch.zeros(1, 1, 7, dtype=torch.float32)",
        (
            "tests/plan/test_plan_warm_start.py::"
            "test_zero_actions_cost_exactly_one_over_the_whole_horizon_on_a_learned_model",
        ),
    ),
    Mutation(
        "warm start: CEM ignores init_mean",
        "duetwm/plan/cem.py",
        "            mean = self.clip(mean)\n",
        "            mean = torch.zeros(H, 7)\n",
        ("tests/plan/test_plan_warm_start.py::test_init_mean_is_where_cem_starts",),
    ),
    Mutation(
        "warm start: MPC passes no init_mean",
        "duetwm/plan/mpc.py",
        "self.generator, init_mean=init)",
        "self.generator, init_mean=None)",
        (
            "tests/plan/test_plan_warm_start.py::test_mpc_passes_the_previous_plan_shifted_by_the_executed_actions",
            "tests/plan/test_plan_mpc.py::test_planner_policy_executes_m_actions_and_warm_starts",
        ),
    ),
    Mutation(
        "warm start: MPC passes the unshifted plan",
        "duetwm/plan/mpc.py",
        "init = shift_plan(self.prev_plan, self.cfg.execute) if",
        "init = self.prev_plan if",
        (
            "tests/plan/test_plan_warm_start.py::test_mpc_passes_the_previous_plan_shifted_by_the_executed_actions",
            "tests/plan/test_plan_mpc.py::test_planner_policy_executes_m_actions_and_warm_starts",
        ),
    ),
    Mutation(
        "warm start: MPC warm-starts although warm_start is off",
        "duetwm/plan/mpc.py",
        "if (self.cfg.warm_start and self.prev_plan is not None)",
        "if (self.prev_plan is not None)",
        ("tests/plan/test_plan_warm_start.py::test_mpc_without_warm_start_always_starts_cold",),
    ),
    Mutation(
        "warm start: server session passes no init_mean",
        "duetwm/serve/policy.py",
        "init_mean = shift_plan(self.prev_plan, E)",
        "init_mean = None",
        ("tests/serve/test_serve_policy.py::test_warm_start_and_seeded_sessions_are_reproducible",),
    ),
    Mutation(
        "resume: epoch order drawn from the global numpy generator",
        "duetwm/train/sampler.py",
        "rng = np.random.default_rng([self.seed, epoch])",
        "rng = np.random.default_rng(np.random.randint(2**31))",
        ("tests/train/test_train_rng.py",),
    ),
    Mutation(
        "resume: dropout in the predictor (global torch generator)",
        "duetwm/models/predictor.py",
        "        x = x + y\n",
        "        x = x + nn.functional.dropout(y, 0.1, self.training)\n",
        ("tests/train/test_train_rng.py",),
    ),
    Mutation(
        "safety: last partial planning step not checked",
        "duetwm/serve/safety.py",
        "boundary = (i + 1) % substeps == 0 or i == len(targets) - 1",
        "boundary = (i + 1) % substeps == 0",
        ("tests/serve/test_serve_safety_last_step.py",),
    ),
    Mutation(
        "training: the optimiser never steps (learns nothing)",
        "duetwm/train/trainer.py",
        "                optimizer.step()\n",
        "                pass  # no update\n",
        ("tests/train/test_train_learns.py",),
    ),
    # --- caught by the first run already: kept so that they stay caught ------------------------------
    Mutation(
        "predictor: block-causal mask lets frames see the future",
        "duetwm/models/predictor.py",
        "return q_frame[:, None] >= k_frame[None, :]",
        "return q_frame[:, None] >= 0 * k_frame[None, :]",
        (
            "tests/models/test_models_dynamics.py::"
            "test_block_causal_future_frame_and_action_do_not_change_earlier_predictions",
        ),
    ),
    Mutation(
        "CEM: elites are the highest costs",
        "duetwm/plan/cem.py",
        "torch.topk(costs, k, largest=False, sorted=True)",
        "torch.topk(costs, k, largest=True, sorted=True)",
        (
            "tests/plan/test_plan_cem.py::test_cem_finds_known_minimum",
            "tests/plan/test_plan_cem.py::test_topk_weights_sum_to_one_and_favour_low_costs",
        ),
    ),
    Mutation(
        "CEM: std not refitted to the elites",
        "duetwm/plan/cem.py",
        "std = (cfg.momentum * std + (1 - cfg.momentum) * new_std).clamp_min(cfg.min_std)",
        "std = std.clamp_min(cfg.min_std)",
        ("tests/plan/test_plan_cem.py::test_cem_finds_known_minimum",),
    ),
    Mutation(
        "cost: joint rule not normalised by the zero-action baseline",
        "duetwm/plan/costs.py",
        "return num / den.clamp_min(_EPS)",
        "return num",
        ("tests/plan/test_plan_cem.py::test_zero_action_cost_is_exactly_one",),
    ),
    Mutation(
        "resume: optimiser state not restored",
        "duetwm/train/trainer.py",
        '            optimizer.load_state_dict(state["optimizer"])\n',
        "",
        ("tests/train/test_train_trainer.py::test_resume_is_exact",),
    ),
    Mutation(
        "resume: data restarts from the first batch",
        "duetwm/train/trainer.py",
        "    sampler.start_step = start_step\n",
        "    sampler.start_step = 0\n",
        ("tests/train/test_train_trainer.py::test_resume_is_exact",),
    ),
    Mutation(
        "safety: table check off",
        "duetwm/serve/safety.py",
        "if target[2] < z_min:",
        "if target[2] < z_min - 1.0:",
        ("tests/serve/test_serve_safety.py::test_below_table",),
    ),
    Mutation(
        "safety: per-step translation limit off",
        "duetwm/serve/safety.py",
        "if d > c.max_translation_per_step:",
        "if d > 10 * c.max_translation_per_step:",
        ("tests/serve/test_serve_safety.py::test_per_step_limits",),
    ),
    Mutation(
        "safety: unsafe streak never stops the episode",
        "duetwm/serve/safety.py",
        "return self.consecutive_unsafe >= self.cfg.max_consecutive_unsafe",
        "return False",
        ("tests/serve/test_serve_safety.py::test_stops_after_three_consecutive_unsafe_steps",),
    ),
]


def check_snippets(mutations: list[Mutation]) -> None:
    """Every snippet occurs exactly once in the current source (else exit with a message naming it)."""
    bad = []
    for m in mutations:
        path = SRC / m.file
        if not path.is_file():
            bad.append(f"{m.name!r}: no such file src/{m.file}")
            continue
        n = path.read_text().count(m.original)
        if n != 1:
            bad.append(
                f"{m.name!r}: its snippet occurs {n} times in src/{m.file} (must be exactly once): " f"{m.original!r}"
            )
    if bad:
        sys.exit("mutate.py: update the MUTATIONS list:\n  " + "\n  ".join(bad))


def copy_src(dest: Path) -> Path:
    out = dest / "src"
    shutil.copytree(SRC, out, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    return out


def env_for(src: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(src)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    env.setdefault("MUJOCO_GL", "egl")
    return env


def check_import_path(python: str, src: Path) -> None:
    """The tests must import the copy, not an installed duetwm."""
    out = subprocess.run(
        [python, "-c", "import duetwm; print(duetwm.__file__)"],
        env=env_for(src),
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    where = out.stdout.strip()
    if out.returncode != 0 or not Path(where).resolve().is_relative_to(src.resolve()):
        sys.exit(
            f"mutate.py: with the copy first on PYTHONPATH, duetwm imports from {where or out.stderr!r}, "
            f"not from {src}"
        )


def run_tests(python: str, src: Path, tests: tuple[str, ...]) -> tuple[int, str]:
    cmd = [python, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tests]
    proc = subprocess.run(cmd, env=env_for(src), cwd=REPO, capture_output=True, text=True)
    return proc.returncode, proc.stdout + proc.stderr


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("-k", metavar="TEXT", help="only the mutations whose name contains TEXT")
    p.add_argument("--list", action="store_true", help="list the mutations and exit")
    p.add_argument("--no-baseline", action="store_true", help="skip the run of the tests on the unmodified sources")
    p.add_argument("--python", default=sys.executable, help="interpreter that runs pytest (default: this one)")
    p.add_argument("-v", "--verbose", action="store_true", help="print the pytest output of survivors and errors")
    args = p.parse_args(argv)

    mutations = [m for m in MUTATIONS if not args.k or args.k.lower() in m.name.lower()]
    if not mutations:
        sys.exit(f"mutate.py: no mutation name contains {args.k!r}")
    check_snippets(mutations)
    if args.list:
        for m in mutations:
            print(f"{m.name}\n    src/{m.file}\n    " + "\n    ".join(m.tests))
        return 0

    with tempfile.TemporaryDirectory(prefix="duet-mutate-") as tmp:
        if not args.no_baseline:
            clean = copy_src(Path(tmp) / "clean")
            check_import_path(args.python, clean)
            tests = tuple(dict.fromkeys(t for m in mutations for t in m.tests))
            print(f"baseline: {len(tests)} test target(s) on the unmodified sources ...", flush=True)
            rc, out = run_tests(args.python, clean, tests)
            if rc != 0:
                print(out[-4000:])
                sys.exit(f"mutate.py: the named tests fail without any mutation (pytest exit {rc}); fix them first")
        rows = []
        for i, m in enumerate(mutations):
            src = copy_src(Path(tmp) / f"m{i:02d}")
            if i == 0:
                check_import_path(args.python, src)
            path = src / m.file
            path.write_text(path.read_text().replace(m.original, m.replacement, 1))
            t0 = time.perf_counter()
            rc, out = run_tests(args.python, src, m.tests)
            result = {0: "SURVIVED", 1: "caught"}.get(rc, f"ERROR ({rc})")
            rows.append((m, result, time.perf_counter() - t0))
            print(f"[{i + 1}/{len(mutations)}] {result:9s} {m.name}", flush=True)
            if args.verbose and rc != 1:
                print(out[-3000:])
            shutil.rmtree(src.parent)

    w = max(len(m.name) for m, _, _ in rows)
    wf = max(len(m.file) for m, _, _ in rows)
    print(f"\n| {'mutation':{w}s} | {'file':{wf}s} | result    | seconds |")
    print(f"| {'-' * w} | {'-' * wf} | --------- | ------- |")
    for m, result, secs in rows:
        print(f"| {m.name:{w}s} | {m.file:{wf}s} | {result:9s} | {secs:7.1f} |")
    caught = sum(r == "caught" for _, r, _ in rows)
    print(f"\n{caught}/{len(rows)} caught, {len(rows) - caught} survived or errored")
    return 0 if caught == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
