#!/usr/bin/env bash
# Command B: set up (Debian packages, .venv) and run the test suite (2 workers).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export QUAKE_GLTF_VALIDATOR_DIR="$PWD/.venv/node"
# loadgroup: tests marked xdist_group share one worker (and its module fixtures); the rest as -n 2 alone
exec .venv/bin/python -m pytest -n 2 --dist loadgroup -p no:cacheprovider "$@"
