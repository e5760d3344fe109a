"""Evaluation: planners and baselines on simulated task suites, paper-style tables, the CPU demo.

``duet eval`` -> :func:`duetwm.eval.runner.evaluate`; ``duet study`` / ``duet demo`` -> :func:`duetwm.eval.study.run_study`;
tables and plots in :mod:`duetwm.eval.tables`.
"""
