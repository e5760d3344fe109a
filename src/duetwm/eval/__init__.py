"""Evaluation: planners and baselines on simulated task suites, paper-style tables, the CPU demo.

``duet eval`` -> :func:`duetwm.eval.runner.evaluate`; ``duet demo`` -> :func:`duetwm.eval.demo.run_demo`;
tables and plots in :mod:`duetwm.eval.tables`.
"""
