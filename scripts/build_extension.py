"""Build the Blender extension zip(s) with Blender's own extension tool, with the wheels it needs.

Blender wants ``blender_manifest.toml`` beside the add-on's ``__init__.py``;
the repository keeps the manifest at the top and the code in ``quake_addon/``,
so this stages both into one folder and runs ``blender_ext.py build`` (shipped
in the bpy module) on it.

A stock Blender has numpy and the standard library only.  What the add-on runs
inside Blender (intensity and its plot, motion, scene models, touch-up edits)
also needs scipy, trimesh, Pillow and matplotlib: their wheels, at the lock
file's versions (requirements/lock.txt), are downloaded per platform into a
cache, named in the staged manifest (``wheels``, ``platforms``) and built with
``--split-platforms``: one zip per platform.  The long stages (preprocessing,
reconstruction, builds) run the pipeline as a command (the add-on's
preferences), so open3d and bpy's other companions never go into the zip.

    python scripts/build_extension.py [--platforms linux-x64,windows-x64,macos-arm64,macos-x64]
        [--out out/extension] [--wheels-cache .venv/addon_wheels] [--offline] [--fetch-only] [--validate-only]
"""
from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: distributions the in-Blender operators import, beyond Blender's numpy (found with the stock-Blender import
#: blocker of tests/addon_ui_driver.py), and their dependencies
ADDON_WHEELS = ("scipy", "trimesh", "pillow", "matplotlib", "contourpy", "kiwisolver", "fonttools", "pyparsing",
                "cycler", "python-dateutil", "tzdata", "packaging")
#: Blender's platform names -> the wheel platform tags pip may take for it (CPython 3.11, Blender 4.2-5.x)
PLATFORMS = {
    "linux-x64": ["manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": ["macosx_11_0_arm64", "macosx_12_0_arm64", "macosx_14_0_arm64"],
    "macos-x64": ["macosx_10_9_x86_64", "macosx_10_13_x86_64", "macosx_10_14_x86_64", "macosx_12_0_x86_64"],
}


def blender_ext_tool() -> Path:
    site = Path(sysconfig.get_paths()["purelib"])
    tools = sorted(site.glob("bpy/*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not tools:
        sys.exit(f"build_extension: Blender's extension tool not found under {site / 'bpy'} (is bpy installed?)")
    return tools[-1]


def locked_versions(names) -> dict[str, str]:
    pins = {}
    for line in (ROOT / "requirements" / "lock.txt").read_text().splitlines():
        m = re.match(r"^([A-Za-z0-9_.-]+)==([^\s;]+)", line.strip())
        if m:
            pins[m.group(1).lower()] = m.group(2)
    missing = [n for n in names if n.lower() not in pins]
    if missing:
        sys.exit(f"build_extension: requirements/lock.txt pins no version of {', '.join(missing)}")
    return {n: pins[n.lower()] for n in names}


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "_", name).lower()


def fetch_wheels(platform: str, cache: Path, *, offline: bool) -> list[Path]:
    """The add-on's wheels for one platform, from the cache or (not ``offline``) PyPI through pip."""
    folder = cache / platform
    folder.mkdir(parents=True, exist_ok=True)
    wheels = []
    for name, version in locked_versions(ADDON_WHEELS).items():
        found = sorted(folder.glob(f"{_norm(name)}-{version}-*.whl"))
        if not found and not offline:
            cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--disable-pip-version-check", "--no-deps",
                   "--only-binary=:all:", "--python-version", "3.11", "--implementation", "cp",
                   "--abi", "cp311", "--abi", "abi3", "--abi", "none", "-d", str(folder), f"{name}=={version}"]
            for tag in PLATFORMS[platform]:
                cmd += ["--platform", tag]
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode != 0:
                sys.exit(f"build_extension: no {platform} wheel of {name}=={version}: {r.stderr.strip()[-400:]}")
            found = sorted(folder.glob(f"{_norm(name)}-{version}-*.whl"))
        if not found:
            sys.exit(f"build_extension: {name}=={version} for {platform} is not in {folder} "
                     "(run without --offline, or scripts/setup.sh for this machine's platform)")
        wheels.append(found[-1])
    return wheels


def stage(dest: Path, wheels: dict[str, list[Path]]) -> Path:
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(ROOT / "quake_addon", dest, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    manifest = (ROOT / "blender_manifest.toml").read_text()
    if wheels:
        (dest / "wheels").mkdir()
        names = []
        for files in wheels.values():
            for w in files:
                if not (dest / "wheels" / w.name).exists():
                    shutil.copy2(w, dest / "wheels" / w.name)
                    names.append(w.name)
        listing = ",\n".join(f'  "./wheels/{n}"' for n in sorted(names))
        keys = (f"# added by scripts/build_extension.py\nplatforms = {sorted(wheels)!r}\n"
                f"wheels = [\n{listing},\n]\n\n").replace("'", '"')
        # top-level keys must come before the first [table] of the manifest
        m = re.search(r"^\[", manifest, flags=re.M)
        at = m.start() if m else len(manifest)
        manifest = manifest[:at] + keys + manifest[at:]
    (dest / "blender_manifest.toml").write_text(manifest)
    return dest


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "out" / "extension"))
    ap.add_argument("--platforms", default="linux-x64",
                    help=f"comma-separated, of {', '.join(PLATFORMS)}; 'none': no wheels (default %(default)s)")
    ap.add_argument("--wheels-cache", default=str(ROOT / ".venv" / "addon_wheels"))
    ap.add_argument("--offline", action="store_true", help="use cached wheels only")
    ap.add_argument("--fetch-only", action="store_true", help="fill the wheel cache and stop")
    ap.add_argument("--validate-only", action="store_true")
    args = ap.parse_args(argv)
    platforms = [] if args.platforms == "none" else [p.strip() for p in args.platforms.split(",") if p.strip()]
    unknown = [p for p in platforms if p not in PLATFORMS]
    if unknown:
        sys.exit(f"build_extension: unknown platform(s) {', '.join(unknown)} (known: {', '.join(PLATFORMS)})")
    wheels = {p: fetch_wheels(p, Path(args.wheels_cache), offline=args.offline) for p in platforms}
    if args.fetch_only:
        return 0
    out = Path(args.out)
    src = stage(out / "source", wheels)
    tool = blender_ext_tool()
    r = subprocess.run([sys.executable, str(tool), "validate", str(src)], capture_output=True, text=True)
    sys.stderr.write(r.stdout + r.stderr)
    if r.returncode != 0 or args.validate_only:
        return r.returncode
    for old in out.glob("*.zip"):
        old.unlink()
    cmd = [sys.executable, str(tool), "build", "--source-dir", str(src), "--output-dir", str(out)]
    if platforms:
        cmd.append("--split-platforms")
    r = subprocess.run(cmd, capture_output=True, text=True)
    sys.stderr.write(r.stdout + r.stderr)
    if r.returncode == 0:
        for z in sorted(out.glob("*.zip")):
            sys.stderr.write(f"{z.name}: {z.stat().st_size / 1e6:.1f} MB\n")
            print(z)
    return r.returncode


if __name__ == "__main__":
    sys.exit(main())
