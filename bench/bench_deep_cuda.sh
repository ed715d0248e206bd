#!/usr/bin/env bash
# The deep model on a CUDA GPU, in a few minutes: CUDA correctness tests, then forward and
# training-step time per pair and peak GPU memory of the paper preset (float32 and mixed
# precision), with the CPU figures of the same machine for comparison.
#
#   bash bench/bench_deep_cuda.sh            # results also in ${OUT:-bench/out}/bench_deep_cuda*.json
#
# Needs a CUDA build of PyTorch in the active environment (the CPU wheel cannot see a GPU):
#   pip install torch --index-url https://download.pytorch.org/whl/cu124
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
out="${OUT:-bench/out}"
mkdir -p "$out"
python - <<'EOF'
import sys, torch
if not torch.cuda.is_available():
    sys.exit(f"no CUDA device visible to torch {torch.__version__} (CUDA build: {torch.version.cuda}); "
             "install a CUDA build of torch")
print("torch", torch.__version__, "CUDA", torch.version.cuda, "device", torch.cuda.get_device_name(0))
EOF
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || true
# CUDA vs CPU layer equality, distinct members against every slot on CUDA (float64 and autocast),
# AMP training with resume (each test skips itself without CUDA)
python -m pytest -q tests/test_deep_layers.py::test_cuda_matches_cpu \
    tests/test_deep_members.py::test_cuda_training_on_distinct_members_equals_every_slot \
    tests/test_deep_train.py::test_cuda_mixed_precision_training_and_resume -p no:cacheprovider
python bench/bench_deep.py --device cuda --batch 1 8 16 --repeats 5 --json "$out/bench_deep_cuda_fp32.json"
python bench/bench_deep.py --device cuda --batch 1 8 16 --repeats 5 --amp --json "$out/bench_deep_cuda_amp.json"
python bench/bench_deep.py --device cpu --batch 1 --repeats 2 --json "$out/bench_deep_cpu_same_machine.json"
