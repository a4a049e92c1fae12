"""Former home of the exposure-region helpers, now in :mod:`stages.imaging` (the ground floor,
so that datasets and the SynthNight renderer need not import the evaluation package).

Only ``stages/dag/evaluate.py`` still imports :class:`RegionThresholds` from here; once it imports
``stages.imaging`` this module is to be deleted. Nothing is defined here.
"""
from stages.imaging import RegionThresholds

__all__ = ["RegionThresholds"]
