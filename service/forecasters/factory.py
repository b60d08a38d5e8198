"""Build a forecaster by name: ``ar`` (embedded default), ``persistence``, ``timesfm``, ``auto``."""

from __future__ import annotations

import logging
import os
from typing import Any

from .ar import ARForecaster
from .base import Forecaster, ForecasterError

log = logging.getLogger(__name__)

NAMES = ("ar", "persistence", "timesfm", "auto")


def make_forecaster(name: str = "ar", **options: Any) -> Forecaster:
    """Return the forecaster called ``name`` built with ``options``."""
    if name == "ar":
        from .ar import ARForecaster

        return ARForecaster(**options)
    if name == "persistence":
        from .persistence import PersistenceForecaster

        return PersistenceForecaster(**options)
    if name == "timesfm":
        from .timesfm_backend import TimesFMForecaster

        return TimesFMForecaster(**options)
    if name == "auto":
        return make_auto_forecaster(**options)
    raise ForecasterError(f"unknown forecaster {name!r}; choose one of {', '.join(NAMES)}")


class AutoARForecaster(ARForecaster):
    """The ``ar`` forecaster as chosen by ``auto``; :meth:`describe` says why (``selection``)."""

    selection: dict[str, Any] = {}

    def describe(self) -> dict:
        return {**super().describe(), "selection": self.selection}


def make_auto_forecaster(
    checkpoint: str | None = None, ar_options: dict[str, Any] | None = None, **timesfm_options: Any
) -> Forecaster:
    """``auto``: TimesFM 2.5 when a checkpoint is configured and loads, else ``ar``.

    The checkpoint is ``checkpoint`` or ``$FMGUARD_TIMESFM_CHECKPOINT`` (a directory holding
    ``model.safetensors``, a ``.safetensors`` file or a hub id). With none configured, or one
    that fails to load, the result is ``ar`` (built with ``ar_options``) and one WARNING is
    logged saying why. The choice is visible to callers: the returned forecaster's ``name``
    (``"timesfm"`` or ``"ar"``) and ``describe()["selection"]`` (requested, chosen, reason).
    ``timesfm_options`` go to :class:`~fmguard.forecasters.timesfm_backend.TimesFMForecaster`.
    """
    from .timesfm_backend import ENV_CHECKPOINT

    source = "option checkpoint" if checkpoint else f"${ENV_CHECKPOINT}"
    checkpoint = checkpoint or os.environ.get(ENV_CHECKPOINT) or None
    if checkpoint is None:
        reason = (
            f"no TimesFM checkpoint configured (set the checkpoint option or ${ENV_CHECKPOINT} "
            "to a directory holding model.safetensors, a .safetensors file or a hub id)"
        )
    else:
        try:
            from .timesfm_backend import TimesFMForecaster

            forecaster = TimesFMForecaster(checkpoint, **timesfm_options)
        except (ImportError, OSError, RuntimeError, ValueError) as exc:
            # ValueError covers CheckpointError and ForecasterError (bad options)
            reason = f"TimesFM checkpoint {checkpoint!r} (from {source}) did not load: {exc}"
        else:
            forecaster.selection = {
                "requested": "auto",
                "chosen": "timesfm",
                "reason": f"TimesFM checkpoint {checkpoint!r} (from {source}) loaded",
            }
            log.info("auto forecaster: timesfm from %s", checkpoint)
            return forecaster
    log.warning("auto forecaster: falling back to ar: %s", reason)
    fallback = AutoARForecaster(**(ar_options or {}))
    fallback.selection = {"requested": "auto", "chosen": "ar", "reason": reason}
    return fallback
