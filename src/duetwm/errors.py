"""The project's error types. Each message names the file, field or message at fault."""

from __future__ import annotations

from typing import Any


class DuetError(Exception):
    """Base class: an error the user can fix (bad input, bad config); the CLI prints it without a traceback."""


class ConfigError(DuetError, ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""


class DataError(DuetError, ValueError):
    """A dataset file is missing, corrupt, truncated or inconsistent."""


class CheckpointError(DuetError, ValueError):
    """A checkpoint or feature cache is missing, corrupt or does not match the config."""


def check(cond: bool, field: str, value: Any, why: str) -> None:
    """Raise :class:`ConfigError` naming ``field`` and ``value`` unless ``cond`` holds."""
    if not cond:
        raise ConfigError(f"config field '{field}' = {value!r}: {why}")
