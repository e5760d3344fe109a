"""Planner search sweep on a trained checkpoint: SR with 95% Wilson intervals against rollouts per planning step.

The sweep itself is :mod:`duetwm.eval.search` (resumable ``duet eval`` entries, one per setting); this script
is its command line. Run ``--list`` first to see the points and their cost.

    python benchmarks/plan_search.py --checkpoint runs/study/train/duet --out runs/plan_search --list
    python benchmarks/plan_search.py --checkpoint runs/study/train/duet --out runs/plan_search --runs 2 --workers 2
"""

from duetwm.eval.search import main

if __name__ == "__main__":
    main()
