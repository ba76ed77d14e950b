#!/usr/bin/env bash
# The device check of issue 5, as one prepared script for a GPU machine (the `device` tool's `run`):
#   bash benchmark/gpu_check.sh            # writes $OUT/gpu-tests.log, $OUT/throughput-gpu.{md,json},
#                                          # $OUT/throughput-conv-gpu.{md,json}
# It installs the package (torch as found on the machine), runs the test suite on CUDA (StaQ's
# device="auto" picks the GPU), then the throughput benchmark on CUDA. Commit the outputs under
# benchmark/results/ (they name the device).
set -uo pipefail
OUT=${OUT:-benchmark/results}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 CUBLAS_WORKSPACE_CONFIG=:4096:8
python3 -m pip install -q -e ".[dev]" 2>&1 | tail -2
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu-device.txt"
timeout 240 python3 -m pytest -q -x tests/test_stacked.py tests/test_buffers.py tests/test_staq.py tests/test_policies.py 2>&1 | tee "$OUT/gpu-tests.log" | tail -5
timeout 300 python3 -m benchmark.throughput --device cuda --threads 4 --out "$OUT/throughput-gpu.md" 2>&1 | tail -30
# conv stacks (issue 11): MinAtar-sized CNN and NatureCNN, M=300
timeout 240 python3 -m benchmark.throughput --device cuda --threads 4 --only conv --out "$OUT/throughput-conv-gpu.md" 2>&1 | tail -12
