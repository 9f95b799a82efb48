import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"
QUAKES = DATA / "quakes"
SAMPLES = ROOT / "samples"

sys.path.insert(0, str(Path(__file__).resolve().parent))


VALIDATOR_VERSION = "2.0.0-dev.3.10"


def validator_dir() -> Path:
    """The npm gltf-validator, installed on first use (skip when node/npm cannot provide it)."""
    where = Path(os.environ.get("QUAKE_GLTF_VALIDATOR_DIR", Path.home() / ".cache" / "quake-addon" / "node"))
    if (where / "node_modules" / "gltf-validator").is_dir() and shutil.which("node"):
        return where
    if not (shutil.which("node") and shutil.which("npm")):
        if os.environ.get("CI"):      # scripts/setup.sh installs node and the validator: CI must have them
            pytest.fail("node/npm missing although scripts/setup.sh installs them")
        pytest.skip("node/npm not available for the glTF validator")
    where.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["npm", "install", "--prefix", str(where), f"gltf-validator@{VALIDATOR_VERSION}"],
                       capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        pytest.skip(f"cannot install gltf-validator: {r.stderr[-500:]}")
    return where
