"""Build a forecaster by name: ``ar`` (embedded default), ``persistence``, ``timesfm``, ``auto``."""

from __future__ import annotations

from typing import Any

from .base import Forecaster, ForecasterError

NAMES = ("ar", "persistence", "timesfm", "auto")


def make_forecaster(name: str = "ar", **options: Any) -> Forecaster:
    """Return the forecaster called ``name`` built with ``options``."""
    if name == "ar":
        from .ar import ARForecaster

        return ARForecaster(**options)
    if name == "persistence":
        from .persistence import PersistenceForecaster

        return PersistenceForecaster(**options)
    raise ForecasterError(f"unknown forecaster {name!r}; choose one of {', '.join(NAMES)}")
