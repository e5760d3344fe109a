"""``python -m duetwm.train [train|encode] ARGS``; the sub-command defaults to ``train``.

This is the entry point for ``torchrun --nproc-per-node K -m duetwm.train --config ...``.
"""

from __future__ import annotations

import argparse
import sys

from duetwm.errors import DuetError
from duetwm.train.cli import add_encode_arguments, add_train_arguments


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = "train"
    if argv and argv[0] in ("train", "encode"):
        command = argv.pop(0)
    parser = argparse.ArgumentParser(prog=f"python -m duetwm.train {command}")
    (add_train_arguments if command == "train" else add_encode_arguments)(parser)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except DuetError as e:
        print(f"duet {command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
