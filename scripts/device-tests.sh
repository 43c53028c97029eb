#!/usr/bin/env bash
# On the device machine: the Python test suite on the GPU (f32 matmuls at full precision, since the tests
# compare against f32/f64 formulas at 1e-6) and `afro bench models` at the paper's sizes.
#   carry: .device (the wheel from `maturin build --release -o .device`, pytest wheels in .device/pytest)
#   usage: device-tests.sh [tests|bench]   (default: both; one device call allows 10 minutes)
set -uo pipefail
OUT=${OUT:-/tmp/afro-out}
what=${1:-all}
mkdir -p "$OUT" /tmp/afro-py
python3 -m pip install -q --no-deps --no-index --target /tmp/afro-py .device/afro-*.whl .device/pytest/*.whl || exit 1
export PYTHONPATH=/tmp/afro-py AFRO_HOME=/tmp/afro-home
{
  nvidia-smi --query-gpu=name,memory.total --format=csv
  if [[ $what == all || $what == tests ]]; then
    # The device has no mujoco/metaworld/mcap: the environment and dataset tests run on the CPU host instead.
    skip=()
    python3 -c "import mujoco, metaworld, mcap" 2>/dev/null || for t in envs parity tasks experts mcap_format; do
      skip+=(--ignore="tests/python/test_$t.py")
    done
    JAX_DEFAULT_MATMUL_PRECISION=highest python3 -m pytest tests/python -q -p no:cacheprovider "${skip[@]}" 2>&1 | tail -15
    python3 -m afro bench models
  fi
  if [[ $what == all || $what == bench ]]; then
    python3 -m afro bench models --compute bf16
    # The Point Transformer keeps [pairs, points, k, C] neighbourhoods: a smaller batch fits one GPU.
    python3 -m afro bench models --encoder point-transformer --windows 24 --policy-batch 32
  fi
} 2>&1 | tee "$OUT/device-tests-$what-log.txt"
