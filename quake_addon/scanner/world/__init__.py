"""Virtual room world with ground truth: stands in for the thesis' real rooms (3.3.9, Table 3.4).

``load_room_spec``/``preset_spec`` give a :class:`RoomSpec`; ``build_room``
turns it into a :class:`VirtualRoom` (triangles with object/material labels,
furniture objects, lights, scan spots) that sensor models ray-cast with
``VirtualRoom.cast`` and that writes its ground-truth scene model with
``VirtualRoom.write_scene_model``.  Formats: docs/room_spec.md; geometry:
docs/scanner_geometry.md.  Pure Python (numpy, scipy, open3d); no bpy.
"""
from .furniture import (  # noqa: F401
    LIBRARY, Material, Part, Piece, ColliderShape, SupportSurface, Texture, build_piece, piece_types,
)
from .roomspec import (  # noqa: F401
    FORMAT, VERSION, RoomSpec, RoomSpecError, FurnitureSpec, LightSpec, OpeningSpec, PatchSpec,
    ScannerSpec, SpotSpec, SurfaceSpec, load_room_spec, parse_room_spec, save_room_spec,
)
from .raycast import OBJECT_LIGHT, OBJECT_MISS, OBJECT_SHELL, RayHits, RayScene  # noqa: F401
from .generator import (  # noqa: F401
    RoomLight, RoomObject, ScanSpot, VirtualRoom, auto_spots, build_room, check_layout,
    collider_penetrations, coverage, large_objects, spot_visibility,
)
from .presets import preset_document, preset_names, preset_spec  # noqa: F401
