"""Earthquake input chain (thesis 3.5 and 4.2.1): records, JMA intensity, simulation motion.

Pure Python (numpy/scipy); never imports bpy.
"""
from .record import QuakeRecord, GAL, STANDARD_GRAVITY, MIN_DURATION_S  # noqa: F401
