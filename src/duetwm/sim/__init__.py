"""The simulated benchmark (MuJoCo through robosuite; no torch): scene, tasks, metrics, shifts, oracle,
scripted data collection, and the Panda kinematics the server's safety filter uses (docs/benchmark.md).

Names are imported lazily so that ``import duetwm.sim`` does not import robosuite (about 2 s).
"""

from duetwm._lazy import lazy_exports

_EXPORTS = {
    "DuetEnv": "env", "make_env": "env", "VIEWS": "env", "ACTION_LIMITS": "env", "RECORD_HZ": "env",
    "home_joint_positions": "env",
    "PandaKinematics": "kinematics",
    "TASKS": "tasks", "SUITES": "tasks", "TaskSpec": "tasks", "StageSpec": "tasks", "EvalCase": "tasks",
    "get_task": "tasks", "get_suite": "tasks", "HOME_STATE": "tasks", "LAYOUTS": "tasks",
    "BACKGROUNDS": "scene",
    "camera_perturbation": "shifts", "perturb_camera": "shifts", "get_background": "shifts",
    "StageTracker": "metrics", "aggregate": "metrics", "pose_errors": "metrics",
    "OraclePolicy": "oracle", "oracle_action": "oracle", "run_oracle": "oracle", "move_towards": "oracle",
    "CollectConfig": "collect", "collect": "collect",
}
__all__ = sorted(_EXPORTS)


__getattr__ = lazy_exports(__name__, _EXPORTS)
