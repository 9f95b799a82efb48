#!/usr/bin/env bash
# Command A: set up (Debian packages, .venv) and run the main job on the bundled samples -> out/demo/
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/quake demo --out "${1:-out/demo}"
