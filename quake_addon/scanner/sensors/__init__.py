"""Sensor models over a virtual room (thesis 3.2.1): the Hokuyo UTM-30LX LRF
(:mod:`.lrf_model`) and the wide-angle camera (:mod:`.camera_model`).  They see
the room only through ``VirtualRoom.cast`` (quake_addon.scanner.world)."""
