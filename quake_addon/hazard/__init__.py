"""Fragility sweeps and the hazard sheet (``quake hazard``): which furniture slides, topples or falls at which
intensity, where it lands, the safe places and what to do; swept on Dask distributed (see pipeline.py)."""
