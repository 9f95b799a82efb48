"""What happened in an experience, without Blender: outcome classification (moved/slid/toppled/fell)."""
