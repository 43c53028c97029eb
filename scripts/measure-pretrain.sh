#!/usr/bin/env bash
# Pretraining variants against random-init encoders: for each NAME=OVERRIDES (space-separated -s values), AFRO
# pretraining on one demo set, then `afro probe` (spread, agent_pos / action-chunk / state-change R² on held-out
# episodes, against 5 random inits). Results: OUT/NAME/probes.json and OUT/NAME/metrics.jsonl; a finished variant
# is skipped (pretraining resumes). PROBE_ARGS are passed to `afro probe` (e.g. `--interval 4`). Usage:
#   scripts/measure-pretrain.sh CONFIG OUT 'default=' 'independent=pretrain.model.teacher_init="independent"' ...
set -euo pipefail
cfg=$1 out=$2
shift 2
afro=${AFRO:-target/release/afro}
for spec in "$@"; do
  name=${spec%%=*} sets=${spec#*=}
  args=(-s "out=\"$out/$name\"")
  for s in $sets; do args+=(-s "$s"); done
  [ -f "$out/$name/probes.json" ] && { echo "$name: done"; continue; }
  start=$(date +%s)
  "$afro" pretrain "$cfg" "${args[@]}" --quiet 2>&1 | grep -v "^Module \|^Warp\|^warning: JAX" || true
  # shellcheck disable=SC2086
  "$afro" probe "$cfg" "${args[@]}" ${PROBE_ARGS:-} --out "$out/$name/probes.json" 2>&1 | grep -v "^Module \|^Warp\|^warning: JAX"
  echo "$name: $(( $(date +%s) - start )) s"
done
