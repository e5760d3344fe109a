"""The project's error types. Each message names the file, field or message at fault."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any


class DuetError(Exception):
    """Base class: an error the user can fix (bad input, bad config); the CLI prints it without a traceback."""


class ConfigError(DuetError, ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""


class DataError(DuetError, ValueError):
    """A dataset file is missing, corrupt, truncated or inconsistent."""


class CheckpointError(DuetError, ValueError):
    """A checkpoint or feature cache is missing, corrupt or does not match the config."""


# EX_TEMPFAIL (sysexits.h): a temporary failure, the job asks to be run again.
REQUEUE_EXIT_CODE = 75


class Preempted(DuetError):
    """A stage stopped on a preemption signal after writing its checkpoint; rerunning the same command
    resumes it. The CLI exits with :data:`REQUEUE_EXIT_CODE`."""


class RenderingError(DuetError):
    """MuJoCo's offscreen rendering cannot start (no EGL / OSMesa driver, or GLFW without a display).

    Attributes: ``backend`` (the ``MUJOCO_GL`` in effect), ``cause`` (the library's error, one line) and
    ``hint`` (what to install or set).
    """

    def __init__(self, backend: str, cause: str, hint: str):
        self.backend, self.cause, self.hint = backend, cause, hint
        super().__init__(f"offscreen rendering (MUJOCO_GL={backend}) cannot start ({cause}); {hint}")

    def __reduce__(self):  # picklable across worker processes
        return type(self), (self.backend, self.cause, self.hint)


class SimulationUnstable(DuetError):
    """MuJoCo found a diverging state (e.g. "Nan, Inf or huge value in QACC") and reset the simulation.

    Raised by :meth:`duetwm.sim.env.DuetEnv.step` (and ``reset``); the episode cannot go on and the
    environment needs a new ``reset``. Attributes: ``step`` (1-based number of the episode's step in which
    it happened, 0: during reset), ``task``, ``seed`` (the episode's reset seed) and ``detail`` (MuJoCo's
    message, which names the first bad degree of freedom).
    """

    def __init__(self, step: int, task: str, seed: int | None, detail: str = ""):
        self.step, self.task, self.seed, self.detail = int(step), task, seed, detail
        super().__init__(
            f"simulation unstable in step {self.step} of {task} (seed {seed}): {detail or 'diverging state'}"
        )

    def __reduce__(self):  # picklable across worker processes
        return type(self), (self.step, self.task, self.seed, self.detail)


def check(cond: bool, field: str, value: Any, why: str) -> None:
    """Raise :class:`ConfigError` naming ``field`` and ``value`` unless ``cond`` holds."""
    if not cond:
        raise ConfigError(f"config field '{field}' = {value!r}: {why}")


class MissingExtra(DuetError, ImportError):
    """An optional part of duetwm is used but its pip extra (``duetwm[sim]``, ...) is not installed."""


def require(module: str, extra: str, what: str):
    """Import and return ``module``, or raise :class:`MissingExtra` with a one-line fix naming ``extra``.

    ``what`` says what needs it (``"the simulator"``); the extras are declared in ``pyproject.toml``.
    """
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise MissingExtra(f"{what} needs the [{extra}] extra ({e}): pip install 'duetwm[{extra}]'") from None


def check_each(obj: Any, section: str, names: Iterable[str], cond: Callable[[Any], bool], why: str) -> None:
    """:func:`check` ``cond(value)`` for each field ``names`` of config ``obj``; errors name ``section.name``."""
    for name in names:
        value = getattr(obj, name)
        check(cond(value), f"{section}.{name}", value, why)


def check_positive(obj: Any, section: str, *names: str) -> None:
    """Each field ``names`` of config ``obj`` must be > 0."""
    check_each(obj, section, names, lambda v: v > 0, "must be > 0")


def check_at_least(obj: Any, section: str, bound: int, *names: str) -> None:
    """Each field ``names`` of config ``obj`` must be >= ``bound``."""
    check_each(obj, section, names, lambda v: v >= bound, f"must be >= {bound}")
