#!/usr/bin/env bash
# One task's protocol (configs/paper.toml) on one GPU, DP3 beside the pretrained-encoder methods (started by
# `device-gpu.sh protocol-start`, which sets the environment):
#   [CONFIG=configs/paper.toml] [PRETRAINED="afro"] device-protocol.sh TASK RUNS_DIR [-s KEY=VALUE ...]
# PRETRAINED lists the methods with a pretraining (afro, dynamo3d, point-mae, pointdif, ...): each one's
# pretraining then policy runs as its own process beside DP3's; the card's memory is shared out evenly. The
# report run at the end covers the methods that finished, DP3 among them when it did.
# A protocol longer than a machine's lease (Adroit's 100 demos) runs in pieces: PRETRAIN_SECONDS=S stops each
# pretraining at its first epoch end after S seconds (saved; no policy then), `device-gpu.sh protocol-return`
# brings its folder and the demos back, and on the next machine (`protocol-carry` here, `setup` there) DP3=0
# leaves out DP3 (filed from the first machine) while the pretraining resumes and its policy follows.
set -uo pipefail
task=$1 runs=$2
shift 2
read -ra pretrained <<< "${PRETRAINED:-afro}"
cfg=("${CONFIG:-configs/paper.toml}" --quiet -s "tasks=[\"$task\"]" -s "out=\"$runs\"" "$@")
stamp() { echo "[$(date -u +%H:%M:%S)] $*"; }
# Each process preallocates its share (JAX's default would take 75 % in the first one).
dp3=${DP3:-1}
case $dp3 in
  0 | 1) ;;
  *) stamp "DP3=$dp3: 1 (the default) runs DP3, 0 leaves it out"; exit 2 ;;
esac
processes=$(( ${#pretrained[@]} + dp3 ))
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-$(python3 -c "print(round(0.9 / $processes, 2))")}
if [ "$dp3" = 1 ]; then
  stamp "dp3: demos, then the policy ($processes processes, each $XLA_PYTHON_CLIENT_MEM_FRACTION of the GPU's memory)"
  python3 -m afro run "${cfg[@]}" -s 'methods=["dp3"]' > "$runs/dp3.log" 2>&1 &
  dp3_pid=$!
  # The demos are ready once the sweep starts its first run (made here, or a `[datasets]` file).
  while ! grep -q "^run 1/" "$runs/dp3.log" 2> /dev/null && kill -0 "$dp3_pid" 2> /dev/null; do sleep 2; done
  grep -q "^run 1/" "$runs/dp3.log" || { stamp "no demos: see dp3.log"; exit 1; }
else
  # The demos come from the machine that ran DP3 (protocol-return demos); `afro pretrain` names them if absent.
  stamp "dp3 left out (DP3=0; $processes processes, each $XLA_PYTHON_CLIENT_MEM_FRACTION of the GPU's memory)"
fi
pids=()
for m in "${pretrained[@]}"; do
  (
    stamp "$m: pretraining"
    python3 -m afro pretrain "${cfg[@]}" ${PRETRAIN_SECONDS:+--max-seconds "$PRETRAIN_SECONDS"} --method "$m" \
      > "$runs/$m.log" 2>&1
    code=$?
    # 75: stopped at PRETRAIN_SECONDS with its state saved, for the next machine to resume.
    [ "$code" -eq 75 ] && { stamp "$m: pretraining stopped at its time limit (resumable)"; exit 75; }
    [ "$code" -eq 0 ] || { stamp "$m done (exit $code)"; exit 1; }
    stamp "$m: policy"
    python3 -m afro train-policy "${cfg[@]}" --method "$m" >> "$runs/$m.log" 2>&1
    code=$?
    stamp "$m done (exit $code)"
    [ "$code" -eq 0 ] && touch "$runs/$m.done"
  ) &
  pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done
# The report run covers the methods that finished: one that failed or was stopped (`device-gpu.sh stop
# METHOD`) would otherwise start its pretraining, or DP3 its policy, again here.
finished=()
if [ "$dp3" = 1 ]; then
  wait "$dp3_pid"
  code=$?
  stamp "dp3 done (exit $code)"
  [ "$code" -eq 0 ] && finished+=(dp3)
fi
for m in "${pretrained[@]}"; do [ -f "$runs/$m.done" ] && finished+=("$m"); done
if [ ${#finished[@]} -gt 0 ]; then
  methods=$(printf '"%s", ' "${finished[@]}")
  python3 -m afro run "${cfg[@]}" -s "methods=[${methods%, }]" > "$runs/report.log" 2>&1
  stamp "report (exit $?)"
else
  stamp "no method finished: no report"
fi
# SAMPLERS=N: each finished policy's last checkpoint evaluated on N episodes with both DDIM updates (the same
# parameters and episodes; scripts/compare-samplers.sh), into $runs/samplers-TASK/.
if [ -n "${SAMPLERS:-}" ]; then
  cks=()
  for m in "${finished[@]}"; do
    for ck in "$runs/$task/$m"/seed*/policy/last.safetensors; do [ -f "$ck" ] && cks+=("$ck"); done
  done
  AFRO="python3 -m afro" EPISODES=$SAMPLERS scripts/compare-samplers.sh "$runs/samplers-$task" "${cks[@]}" \
    > "$runs/samplers.log" 2>&1
  stamp "samplers (exit $?)"
fi
