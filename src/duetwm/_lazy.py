"""Lazy package exports: ``duetwm.models.WorldModel`` works without importing torch at ``import duetwm.models``.

Packages whose config sections are read by the (torch-free) config loader and the simulator keep their
heavy modules out of ``__init__`` and resolve names on first access instead.
"""

from __future__ import annotations

import importlib


def lazy_exports(package: str, exports: dict[str, str]):
    """A module ``__getattr__`` resolving ``name`` from ``exports[name]``: a submodule name
    (``"clips"`` -> ``package.clips``) or an absolute module path."""

    def __getattr__(name: str):
        if name in exports:
            mod = exports[name]
            return getattr(importlib.import_module(mod if mod.startswith("duetwm.") else f"{package}.{mod}"), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__
