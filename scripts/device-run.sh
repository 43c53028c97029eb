#!/usr/bin/env bash
# Runs on the device machine (GPU, its own Python and JAX, no Rust): installs the carried abi3 wheel into a
# target folder and runs the GPU measurements of the foundation. Results go to $OUT.
#   carry: .device (holds the wheel built by `maturin build --release -o .device`)
set -uo pipefail
OUT=${OUT:-/tmp/afro-out}
mkdir -p "$OUT" /tmp/afro-py
python3 -m pip install -q --no-deps --no-index --target /tmp/afro-py .device/afro-*.whl || exit 1
export PYTHONPATH=/tmp/afro-py AFRO_HOME=/tmp/afro-home
run() { echo "+ afro $*"; python3 -m afro "$@"; }
{
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
  run doctor
  run compile configs/models/mlp.toml --emit stablehlo --output pred | head -3
  run compile configs/models/mlp.toml --emit export --out "$OUT/mlp.jaxexport"
  run fit --steps 300
  run bench lowering --json "$OUT/bench_f32.json"
  run bench lowering --compute bf16 --json "$OUT/bench_bf16.json"
  run bench lowering --dit-tokens 1 --dit-batch 3072 --mlp-batch 65536 --json "$OUT/bench_afro_shapes.json"
} 2>&1 | tee "$OUT/device-log.txt"
