"""Build the Blender extension zip with Blender's own extension tool.

Blender wants ``blender_manifest.toml`` beside the add-on's ``__init__.py``;
the repository keeps the manifest at the top and the code in ``quake_addon/``,
so this stages both into one folder and runs ``blender_ext.py build`` (shipped
in the bpy module) on it.

    python scripts/build_extension.py [--out out/extension] [--validate-only]
"""
from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def blender_ext_tool() -> Path:
    site = Path(sysconfig.get_paths()["purelib"])
    tool = site / "bpy" / "5.0" / "scripts" / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
    if not tool.exists():
        sys.exit(f"build_extension: Blender's extension tool not found at {tool} (is bpy installed?)")
    return tool


def stage(dest: Path) -> Path:
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(ROOT / "quake_addon", dest, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    shutil.copy2(ROOT / "blender_manifest.toml", dest / "blender_manifest.toml")
    return dest


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "out" / "extension"))
    ap.add_argument("--validate-only", action="store_true")
    args = ap.parse_args(argv)
    out = Path(args.out)
    src = stage(out / "source")
    tool = blender_ext_tool()
    cmd = [sys.executable, str(tool), "validate", str(src)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    sys.stderr.write(r.stdout + r.stderr)
    if r.returncode != 0:
        return r.returncode
    if args.validate_only:
        return 0
    r = subprocess.run([sys.executable, str(tool), "build", "--source-dir", str(src), "--output-dir", str(out)],
                       capture_output=True, text=True)
    sys.stderr.write(r.stdout + r.stderr)
    if r.returncode == 0:
        for z in sorted(out.glob("*.zip")):
            print(z)
    return r.returncode


if __name__ == "__main__":
    sys.exit(main())
