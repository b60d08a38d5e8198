"""Forecasters behind one interface (:class:`Forecaster`)."""

from .base import Forecast, Forecaster, ForecasterError
from .factory import NAMES, make_forecaster

__all__ = ["NAMES", "Forecast", "Forecaster", "ForecasterError", "make_forecaster"]
