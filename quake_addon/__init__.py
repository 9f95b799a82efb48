"""Earthquake experience from a scanned room: a Blender add-on and a headless pipeline.

Importing this package (or any subpackage outside ``blender/`` and
``operators/``) never imports bpy, so the core runs in any Python.  Blender
classes are imported and registered inside :func:`register` only.
"""
__version__ = "0.1.0"


def register():
    from .operators import register as _register
    _register()


def unregister():
    from .operators import unregister as _unregister
    _unregister()
