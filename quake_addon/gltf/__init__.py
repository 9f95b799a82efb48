"""glTF 2.0 documents without Blender: the GLB container, axes, recorded animation, the experience's variants.

:mod:`.glb` reads and writes GLB files and appends accessors; :mod:`.animation`
writes recorded motion as compact animation channels; :mod:`.experience`
turns the exported experience into the two files engines and the web player
use (``experience.glb`` baked, ``experience_live.glb`` live).  The Blender
side (``quake_addon.blender.export_gltf``) only gathers what is in the scene.
"""
