"""Scanning subsystem (thesis 3.2): device drivers (Hokuyo SCIP 2.0, Dynamixel MX-28,
camera), emulators on pseudo-terminals, virtual rooms with ground truth, scan
sessions (preprocessing into panoramas and point clouds: :mod:`quake_addon.preprocess`).

Pure Python; never imports bpy.
"""
