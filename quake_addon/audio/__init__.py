"""Sound: the ground-shaking rumble (thesis 3.5.2) and WAV I/O. Pure Python, no bpy."""
