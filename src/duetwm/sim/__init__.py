"""The simulated benchmark (MuJoCo through robosuite; no torch): scene, tasks, metrics, shifts, oracle,
scripted data collection, and the Panda kinematics the server's safety filter uses (docs/benchmark.md).

Modules: ``env`` (``DuetEnv``, ``make_env``; imports robosuite), ``tasks``, ``scene``, ``metrics``,
``shifts``, ``oracle``, ``collect``, ``kinematics``.
"""

from duetwm.quiet import quiet_known_noise

quiet_known_noise()  # before any module of this package imports robosuite (worker processes too)
