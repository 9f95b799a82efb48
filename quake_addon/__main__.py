"""``python -m quake_addon``: the same command line as ``quake``."""
import sys

from .cli import main

sys.exit(main())
