#!/usr/bin/env bash
# One task's protocol (configs/paper.toml) on one GPU, DP3 beside AFRO (started by `device-gpu.sh
# protocol-start`, which sets the environment): [CONFIG=configs/paper.toml] device-protocol.sh TASK RUNS_DIR [-s KEY=VALUE ...]
set -uo pipefail
task=$1 runs=$2
shift 2
cfg=("${CONFIG:-configs/paper.toml}" --quiet -s "tasks=[\"$task\"]" -s "out=\"$runs\"" "$@")
stamp() { echo "[$(date -u +%H:%M:%S)] $*"; }
stamp "dp3: demos, then the policy"
python3 -m afro run "${cfg[@]}" -s 'methods=["dp3"]' > "$runs/dp3.log" 2>&1 &
dp3=$!
# The demos are ready once the sweep starts its first run (made here, or a `[datasets]` file).
while ! grep -q "^run 1/" "$runs/dp3.log" 2> /dev/null && kill -0 "$dp3" 2> /dev/null; do sleep 2; done
grep -q "^run 1/" "$runs/dp3.log" || { stamp "no demos: see dp3.log"; exit 1; }
stamp "afro: pretraining"
# The pretrained encoder alone (PyTorch names, a few hundred KB) comes back with the results; the checkpoints
# (tens of MB with the forward model and optimiser) stay on the machine.
export_encoder() {
  for ck in "$runs/$task"/pretrain-afro/seed*/last.safetensors; do
    python3 -m afro export encoder "$ck" --out "$(dirname "$ck")/encoder.safetensors" || return 1
  done
}
python3 -m afro pretrain "${cfg[@]}" --method afro > "$runs/afro.log" 2>&1 && export_encoder >> "$runs/afro.log" 2>&1 &&
  stamp "afro: policy" && python3 -m afro train-policy "${cfg[@]}" --method afro >> "$runs/afro.log" 2>&1
stamp "afro done (exit $?)"
wait "$dp3"
stamp "dp3 done (exit $?)"
python3 -m afro run "${cfg[@]}" > "$runs/report.log" 2>&1
stamp "report (exit $?)"
