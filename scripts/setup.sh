#!/usr/bin/env bash
# Set up kittiodom on a Debian machine with Python >= 3.11: system libraries and a virtual
# environment in .venv with the package (editable), PyTorch (CPU build), Dask (the cluster extra)
# and the test tools.
# Idempotent: a second run only checks. Set KITTIODOM_TEST_DEPS=1 to add the browser used by
# the report tests (Debian's chromium) and the optional systems (genz-icp, small-gicp, kiss-slam).
set -euo pipefail
cd "$(dirname "$0")/.."

SUDO=""
if [ "$(id -u)" != "0" ]; then SUDO="sudo"; fi
need_apt=()
dpkg -s libusb-1.0-0 >/dev/null 2>&1 || need_apt+=(libusb-1.0-0)          # open3d needs it at import
dpkg -s libgomp1 >/dev/null 2>&1 || need_apt+=(libgomp1)
if [ "${KITTIODOM_TEST_DEPS:-0}" = "1" ]; then
  command -v chromium >/dev/null 2>&1 || need_apt+=(chromium)
fi
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "setup: installing ${need_apt[*]} (apt-get)"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need_apt[@]}" >/dev/null
fi

# pip's own notes about local mirror folders are noise here; real errors still show.
pipq() { python -m pip "$@" 2>&1 | { grep -v -e "is neither a file nor a directory" -e "BuildBackendWarning" || true; }; return "${PIPESTATUS[0]}"; }

PY="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $($PY --version)"
  "$PY" -m venv .venv
fi
. .venv/bin/activate
pipq install -q --disable-pip-version-check --upgrade pip || true
# The CPU build of PyTorch; a plain `torch` requirement would pull a multi-GB CUDA build.
# Users with a GPU install their CUDA build of torch (>= 2.1) first and this step keeps it.
if ! python -c "import torch" >/dev/null 2>&1; then
  pipq install -q --disable-pip-version-check "torch==2.13.0"
fi
pipq install -q --disable-pip-version-check -e ".[deep,cluster,test]"
if [ "${KITTIODOM_TEST_DEPS:-0}" = "1" ]; then   # the optional systems, so that the tests exercise them
  pipq install -q --disable-pip-version-check -e ".[systems,bags]"
fi
python -c "import open3d, kiss_icp, pypatchworkpp, fpsample, h5py, torch, distributed" \
  || { echo "setup: an installed package fails to import" >&2; exit 1; }
echo "setup: ready (.venv)"
