#!/usr/bin/env bash
# Set up (scripts/setup.sh, with the test browser) and run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
KITTIODOM_TEST_DEPS=1 bash scripts/setup.sh
. .venv/bin/activate
export KITTIODOM_NO_PROGRESS=1 MPLBACKEND=Agg
# pytest-xdist: one test process a core, at most 4 (KITTIODOM_TEST_WORKERS=N sets it, 0 runs in this process)
WORKERS="${KITTIODOM_TEST_WORKERS:-$(python -c 'import os; print(min(4, len(os.sched_getaffinity(0))))')}"
python -P -m pytest -q -n "$WORKERS" "$@"  # -P: the repository root is not on sys.path, only the installed names
