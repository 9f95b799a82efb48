"""Build an experience: scene model + earthquake record -> simulation, sound, viewer, frames.

Runs the same way as the ``quake build`` command, as a plain script or inside Blender:

    python scripts/build.py SCENE --quake RECORD... --intensity 6- --duration 120 \\
        --render none|preview|final [--frames A-B] --out EXPERIENCE [--json]
    blender -b -P scripts/build.py -- SCENE --quake RECORD... --out EXPERIENCE

Inside Blender everything before ``--`` is Blender's own command line and is
dropped.  The repository root is put on ``sys.path`` so the project imports
without being installed.  See quake_addon/blender/experience.py and
docs/rendering.md.
"""
from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def script_argv(argv: list[str]) -> list[str]:
    """The script's own arguments: after ``--`` when there is one (Blender), else argv[1:]."""
    return argv[argv.index("--") + 1:] if "--" in argv else argv[1:]


def run(argv: list[str] | None = None) -> int:
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from quake_addon.blender.experience import main
    return main(script_argv(sys.argv if argv is None else argv), prog="build.py")


if __name__ == "__main__":
    code = run()
    if code:
        sys.exit(code)   # inside Blender a zero exit would also end the session; let -b end it
