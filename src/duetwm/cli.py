"""The ``duet`` command: parses arguments and hands over to the stage that does the work.

Each stage module exposes ``add_parser(subparsers)``, which adds its sub-command and sets
``func(args) -> int | None`` on the parsed namespace. Heavy imports stay inside ``func`` so that
``duet --help`` is quick. A command module that cannot be imported is an error, never a missing command.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from duetwm.errors import REQUEUE_EXIT_CODE, DuetError, Preempted

# (module providing add_parser). Order = order in `duet --help`.
COMMAND_MODULES = (
    "duetwm.models.info",  # duet info
    "duetwm.data.cli",  # duet data index|inspect|clip
    "duetwm.sim.cli",  # duet collect
    "duetwm.train.cli",  # duet encode, duet train
    "duetwm.train.import_vjepa2",  # duet import vjepa2-ac
    "duetwm.eval.cli",  # duet eval, duet demo
    "duetwm.analysis.cli",  # duet analyze latents|patches
    "duetwm.serve.cli",  # duet serve
    "duetwm.doctor",  # duet doctor
    "duetwm.hub",  # duet push
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="duet", description="Cross-view latent world models and latent planning (DUET-DINO)."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_parser(sub)
    return parser


def headless_rendering() -> None:
    """Render offscreen with EGL when no display is there and the user chose no MuJoCo GL backend
    (the one place every rendering command goes through; a user's own ``MUJOCO_GL`` always wins)."""
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def main(argv: list[str] | None = None) -> int:
    headless_rendering()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except Preempted as e:
        print(f"duet {args.command}: {e} (exit {REQUEUE_EXIT_CODE}: requeue me)", file=sys.stderr)
        return REQUEUE_EXIT_CODE
    except DuetError as e:
        print(f"duet {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"duet {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
