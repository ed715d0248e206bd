#!/usr/bin/env bash
# Set up (scripts/setup.sh, with the test browser) and run the whole test suite.
# KITTIODOM_TEST_WORKERS=N: test processes (pytest-xdist; default one a core, at most 4; 0 runs in
# this process). KITTIODOM_TEST_SETUP=0: skip the set-up and test what .venv holds.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ "${KITTIODOM_TEST_SETUP:-1}" != "0" ]; then
  KITTIODOM_TEST_DEPS=1 bash scripts/setup.sh
fi
. .venv/bin/activate
export KITTIODOM_NO_PROGRESS=1 MPLBACKEND=Agg
WORKERS="${KITTIODOM_TEST_WORKERS:-$(python -c 'import os; print(min(4, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))')}"
python -P -m pytest -q -n "$WORKERS" "$@"  # -P: the repository root is not on sys.path, only the installed names
