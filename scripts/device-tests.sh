#!/usr/bin/env bash
# On the device machine: the Python test suite on the GPU (f32 matmuls at full precision, since the tests
# compare against f32/f64 formulas at 1e-6) and `afro bench models` at the paper's sizes.
#   carry: .device (the wheel from `maturin build --release -o .device`, pytest wheels in .device/pytest)
set -uo pipefail
OUT=${OUT:-/tmp/afro-out}
mkdir -p "$OUT" /tmp/afro-py
python3 -m pip install -q --no-deps --no-index --target /tmp/afro-py .device/afro-*.whl .device/pytest/*.whl || exit 1
export PYTHONPATH=/tmp/afro-py AFRO_HOME=/tmp/afro-home
{
  nvidia-smi --query-gpu=name,memory.total --format=csv
  JAX_DEFAULT_MATMUL_PRECISION=highest python3 -m pytest tests/python -q -p no:cacheprovider 2>&1 | tail -15
  python3 -m afro bench models
  python3 -m afro bench models --compute bf16
} 2>&1 | tee "$OUT/device-tests-log.txt"
