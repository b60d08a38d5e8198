"""Forecasters behind one interface (:class:`Forecaster`)."""

from .base import Forecast, Forecaster, ForecasterError, Forecasts, RowBlocks, SeriesKey
from .factory import NAMES, make_forecaster

__all__ = [
    "NAMES",
    "Forecast",
    "Forecaster",
    "ForecasterError",
    "Forecasts",
    "RowBlocks",
    "SeriesKey",
    "make_forecaster",
]
