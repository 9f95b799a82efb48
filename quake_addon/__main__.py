"""``python -m quake_addon``: the same command line as ``quake``."""
import sys

from .cli import main

if __name__ == "__main__":     # not when a spawned worker process (quake hazard's Dask cluster) imports it
    sys.exit(main())
