"""Optional modules: import one that may not exist yet (a subcommand, a router, a benchmark)."""

from __future__ import annotations

import importlib
from types import ModuleType


def import_optional(module_name: str) -> ModuleType | None:
    """``module_name`` imported, or None when that module itself (or a package above it) does
    not exist; a missing module that it imports in turn still raises ``ModuleNotFoundError``."""
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and module_name.startswith(exc.name):
            return None
        raise
