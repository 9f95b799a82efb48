"""The Khronos glTF Validator (npm ``gltf-validator``, pinned by scripts/setup.sh) run on a file."""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path


def validate_glb(path, validator_dir, *, script=None, timeout_s: float = 120.0) -> dict:
    """Run the Khronos glTF Validator (npm ``gltf-validator`` under ``validator_dir``) on a file.

    Returns the validator's report (``issues.numErrors`` etc.).  Needs node.
    """
    script = Path(script) if script else Path(__file__).resolve().parents[2] / "scripts" / "validate_gltf.js"
    env = dict(os.environ, NODE_PATH=str(Path(validator_dir) / "node_modules"))
    r = subprocess.run(["node", str(script), str(path)], capture_output=True, text=True, timeout=timeout_s, env=env)
    if r.returncode not in (0, 1) or not r.stdout.strip():
        raise RuntimeError(f"glTF validator failed (exit {r.returncode}): {r.stderr[-2000:]}")
    return json.loads(r.stdout)
