#!/usr/bin/env bash
# On the device machine (GPU, its own Python and JAX, no Rust, no MuJoCo): AFRO pretraining variants on a
# carried demo set, each probed against random inits (scripts/measure-pretrain.sh), and the pretraining step's
# throughput with pair lists and with shared frames. Needs only the afro wheel and the demos:
#   locally: maturin build --release -o .device; cp DEMOS.mcap .device/measure/TASK.mcap (+ the config)
#   carry .device -> scripts/device-measure.sh start VARIANTS...   (runs in its own session, returns at once)
#                 -> scripts/device-measure.sh wait SECONDS         (returns what finished, under $OUT)
#   or, in one call: scripts/device-measure.sh groups CONFIG GROUPS   (groups of variants side by side)
set -uo pipefail
OUT=${OUT:-/tmp/afro-out}
what=${1:-start}
shift || true
export PYTHONPATH=/tmp/afro-py AFRO_HOME=/tmp/afro-home
runs=${RUNS:-$PWD/.device-runs/measure}
# The carried wheel, an `afro` command for scripts/measure-pretrain.sh, and the GPU's name beside the results.
install_afro() {
  mkdir -p /tmp/afro-py /tmp/afro-bin "$runs"
  python3 -m pip install -q --no-deps --no-index --target /tmp/afro-py .device/afro-*.whl || exit 1
  printf '#!/bin/sh\nexec python3 -m afro "$@"\n' > /tmp/afro-bin/afro && chmod +x /tmp/afro-bin/afro
  nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$runs/gpu.txt"
}
case $what in
  start)
    install_afro
    # The variants one after another in their own session, so they go on between calls.
    AFRO=/tmp/afro-bin/afro PROBE_ARGS="--interval 4" setsid nohup scripts/measure-pretrain.sh \
      .device/measure/measure.toml "$runs" "$@" > "$runs/variants.log" 2>&1 < /dev/null &
    sleep "${WAIT:-5}"
    ;;
  groups)
    # Variant groups side by side on the one GPU, one process per line of GROUPS (variants separated by `|`,
    # each NAME=OVERRIDES as for `start`; a line's variants run one after another), each process limited to
    # MEM of the card's memory; waits up to WAIT seconds (default 400) in this call:
    #   scripts/device-measure.sh groups .device/measure/measure.toml .device/measure/groups.txt
    cfg=$1 groups=$2
    install_afro
    i=0
    while IFS= read -r line; do
      [ -n "$line" ] || continue
      IFS='|' read -ra variants <<< "$line"
      i=$((i + 1))
      XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM:-0.13} PYTHONUNBUFFERED=1 AFRO=/tmp/afro-bin/afro PROBE_ARGS="--interval 4" \
        setsid nohup scripts/measure-pretrain.sh "$cfg" "$runs" "${variants[@]}" > "$runs/group$i.log" 2>&1 < /dev/null &
    done < "$groups"
    deadline=$(( $(date +%s) + ${WAIT:-400} ))
    while pgrep -f measure-pretrain.sh > /dev/null && [ "$(date +%s)" -lt "$deadline" ]; do sleep 5; done
    for log in "$runs"/group*.log; do echo "== $log"; grep -v '^Module \|^Warp\||' "$log" | tail -4; done
    ;;
  bench)
    /tmp/afro-bin/afro bench models --case afro "$@" 2>&1 | grep -v '^Module ' | tee -a "$runs/bench.txt"
    ;;
  wait)
    deadline=$(( $(date +%s) + ${1:-60} ))
    while pgrep -f measure-pretrain.sh > /dev/null && [ "$(date +%s)" -lt "$deadline" ]; do sleep 5; done
    ;;
esac
# Everything small that exists so far (no checkpoints).
mkdir -p "$OUT"
(cd "$runs" && find . -type f \( -name '*.json' -o -name '*.jsonl' -o -name '*.txt' -o -name '*.log' \) -print0 \
  | tar --null -czf "$OUT/measure.tgz" -T -)
grep -v '^Module ' "$runs/variants.log" 2>/dev/null | tail -40
