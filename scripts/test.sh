#!/usr/bin/env bash
# Set up (scripts/setup.sh, with the test browser) and run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
KITTIODOM_TEST_DEPS=1 bash scripts/setup.sh
. .venv/bin/activate
export KITTIODOM_NO_PROGRESS=1 MPLBACKEND=Agg
python -P -m pytest -q "$@"  # -P: the repository root is not on sys.path, only the installed names
