#!/usr/bin/env bash
# One task's protocol (configs/paper.toml) on one GPU, DP3 beside the pretrained-encoder methods (started by
# `device-gpu.sh protocol-start`, which sets the environment):
#   [CONFIG=configs/paper.toml] [PRETRAINED="afro"] device-protocol.sh TASK RUNS_DIR [-s KEY=VALUE ...]
# PRETRAINED lists the methods with a pretraining (afro, dynamo3d, point-mae, pointdif, ...): each one's
# pretraining then policy runs as its own process beside DP3's; the card's memory is shared out evenly. The
# report run at the end covers DP3 and the methods that finished.
set -uo pipefail
task=$1 runs=$2
shift 2
read -ra pretrained <<< "${PRETRAINED:-afro}"
cfg=("${CONFIG:-configs/paper.toml}" --quiet -s "tasks=[\"$task\"]" -s "out=\"$runs\"" "$@")
stamp() { echo "[$(date -u +%H:%M:%S)] $*"; }
# Each process preallocates its share (JAX's default would take 75 % in the first one).
processes=$(( ${#pretrained[@]} + 1 ))
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-$(python3 -c "print(round(0.9 / $processes, 2))")}
stamp "dp3: demos, then the policy ($processes processes, each $XLA_PYTHON_CLIENT_MEM_FRACTION of the GPU's memory)"
python3 -m afro run "${cfg[@]}" -s 'methods=["dp3"]' > "$runs/dp3.log" 2>&1 &
dp3=$!
# The demos are ready once the sweep starts its first run (made here, or a `[datasets]` file).
while ! grep -q "^run 1/" "$runs/dp3.log" 2> /dev/null && kill -0 "$dp3" 2> /dev/null; do sleep 2; done
grep -q "^run 1/" "$runs/dp3.log" || { stamp "no demos: see dp3.log"; exit 1; }
pids=()
for m in "${pretrained[@]}"; do
  (
    stamp "$m: pretraining"
    python3 -m afro pretrain "${cfg[@]}" --method "$m" > "$runs/$m.log" 2>&1 || { stamp "$m done (exit $?)"; exit 1; }
    stamp "$m: policy"
    python3 -m afro train-policy "${cfg[@]}" --method "$m" >> "$runs/$m.log" 2>&1
    code=$?
    stamp "$m done (exit $code)"
    [ "$code" -eq 0 ] && touch "$runs/$m.done"
  ) &
  pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done
wait "$dp3"
stamp "dp3 done (exit $?)"
# The report run covers DP3 and the methods whose policy finished: one that failed or was stopped
# (`device-gpu.sh stop METHOD`) would otherwise start its pretraining again here.
finished=()
for m in "${pretrained[@]}"; do [ -f "$runs/$m.done" ] && finished+=("$m"); done
methods=$(printf '"%s", ' dp3 "${finished[@]}")
python3 -m afro run "${cfg[@]}" -s "methods=[${methods%, }]" > "$runs/report.log" 2>&1
stamp "report (exit $?)"
# SAMPLERS=N: each finished policy's last checkpoint evaluated on N episodes with both DDIM updates (the same
# parameters and episodes; scripts/compare-samplers.sh), into $runs/samplers-TASK/.
if [ -n "${SAMPLERS:-}" ]; then
  cks=()
  for m in dp3 "${finished[@]}"; do
    for ck in "$runs/$task/$m"/seed*/policy/last.safetensors; do [ -f "$ck" ] && cks+=("$ck"); done
  done
  AFRO="python3 -m afro" EPISODES=$SAMPLERS scripts/compare-samplers.sh "$runs/samplers-$task" "${cks[@]}" \
    > "$runs/samplers.log" 2>&1
  stamp "samplers (exit $?)"
fi
